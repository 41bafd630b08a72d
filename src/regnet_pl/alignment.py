"""Alignment score: how well the depth edges of a projected LiDAR scan line up with the image's edges.

A target-free check of an extrinsic ``T_cam_velo`` on one frame, after Levinson & Thrun, "Automatic
Online Calibration of Cameras and Lasers" (RSS 2013). Higher is better; it is meant to compare
calibrations of the same frame (or means over the same frames), not frames with each other.

Definition (kept stable: tests, classical baselines and evaluation reuse it):

1. Image side, :func:`image_edge_idt`. Edge magnitude ``E(p) = max_q |I(p) - I(q)| / 255`` over the 8
   neighbours q of pixel p of the grey image (Levinson's). Inverse distance transform
   ``D(p) = α E(p) + (1 - α) max_q E(q) γ^d(p, q)`` with the chessboard distance d, α = 1/3 and
   γ = 0.9 per pixel, truncated at the radius where γ^d < 0.01. D ∈ [0, 1] rewards being near a strong
   edge smoothly. (Levinson used γ = 0.98 on 640×480 images; on KITTI's 1242×375 that leaves 1-3 % of
   contrast for a 5 cm error, γ = 0.9 gives 3-9 %. Pass ``gamma=0.98`` for a wider basin.) About 45 ms
   per 1242×375 image on one core; compute it once per image.
2. LiDAR side, :func:`depth_edge_weights`, on the z-buffered inverse-depth image of the scan under the
   calibration being scored. For each pixel holding a point: the gap ``g`` (metres) between that point
   and the farthest point within a 5×5 window; ``w = g^0.5`` where ``g >= 1 m``, else 0. Only the near
   side of a depth discontinuity gets weight — the points on an object's silhouette, which is where the
   image has an edge. Computed in the image plane, it needs no ring order and works on any scan; the
   price: a background point seen through a gap between foreground points (parallax between the two
   sensors, or a scan sparser than the pixels) counts as an edge too.
3. ``score = Σ w(p) D(p) / Σ w(p)`` over the pixels that hold a point: the mean edge proximity of the
   LiDAR depth edges, in [0, 1]; 0 when no depth edge falls into the image.

On the real KITTI sample (10 frames) the mean score drops by 4-26 % for a 1° rotation about any axis
and by 3-9 % for 5 cm sideways or vertically (see tests/test_alignment.py). A 5 cm shift along the
viewing direction moves points by ``u Δz / z`` ≲ 1-2 px and is not resolved by one camera frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from regnet_pl.data.frame import Frame
from regnet_pl.projection import ArrayLike, project_inverse_depth

__all__ = ["ALPHA", "GAMMA", "MIN_GAP_M", "POWER", "WINDOW", "alignment_score", "depth_edge_weights",
           "frame_scores", "image_edge_idt"]

ALPHA = 1 / 3
GAMMA = 0.9
WINDOW = 5
MIN_GAP_M = 1.0
POWER = 0.5
_TRUNCATION = 0.01  # the IDT ignores edges farther than where γ^d drops below this


def _grey(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or not (
            image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        shape = getattr(image, "shape", None)
        raise ValueError(f"image: expected an H×W×3 RGB or H×W grey uint8 array, got "
                         f"{type(image).__name__} {shape} {getattr(image, 'dtype', '')}")
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def image_edge_idt(image: np.ndarray, alpha: float = ALPHA, gamma: float = GAMMA) -> np.ndarray:
    """H×W float32 inverse distance transform of the image's edges, in [0, 1] (see the module docstring).

    image: H×W×3 RGB or H×W grey, uint8. Computed once per image; reuse it for every calibration scored.
    """
    if not 0 <= alpha <= 1 or not 0 < gamma < 1:
        raise ValueError(f"alpha must be in [0, 1] and gamma in (0, 1), got alpha={alpha}, gamma={gamma}")
    grey = _grey(image)
    square = np.ones((3, 3), np.uint8)
    up = cv2.subtract(cv2.dilate(grey, square), grey)
    down = cv2.subtract(grey, cv2.erode(grey, square))
    edges = cv2.max(up, down).astype(np.float32) / 255
    # After n rounds, decay[p] = max over q within chessboard distance n of E(q) γ^d(p, q).
    decay, grown = edges.copy(), np.empty_like(edges)
    for _ in range(math.ceil(math.log(_TRUNCATION) / math.log(gamma))):
        cv2.dilate(decay, square, dst=grown)
        np.maximum(edges, grown * np.float32(gamma), out=decay)
    return alpha * edges + (1 - alpha) * decay


def depth_edge_weights(inverse_depth: ArrayLike, window: int = WINDOW, min_gap: float = MIN_GAP_M,
                       power: float = POWER) -> np.ndarray:
    """H×W depth-discontinuity weights of a z-buffered inverse-depth image (1/m, 0 = no point).

    For each pixel with a point: ``gap = 1 / min(inverse depth within the window × window pixels around
    it) - its depth`` (metres to the farthest neighbour); weight ``gap ** power`` where
    ``gap >= min_gap``, else 0. Empty pixels weigh 0.
    """
    D = inverse_depth.detach().cpu().numpy() if isinstance(inverse_depth, torch.Tensor) else inverse_depth
    if not isinstance(D, np.ndarray) or D.ndim != 2 or D.dtype not in (np.float32, np.float64):
        raise ValueError(f"inverse_depth: expected an H×W float image, got {getattr(D, 'shape', D)!r}")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window: expected an odd positive size in pixels, got {window}")
    occupied = D > 0
    # cv2.erode's border is +inf-like, so the image border creates no gap
    far = cv2.erode(np.where(occupied, D, np.inf).astype(D.dtype), np.ones((window, window), np.uint8))
    gap = np.zeros_like(D)
    gap[occupied] = 1 / far[occupied] - 1 / D[occupied]
    return np.where(gap >= min_gap, gap, 0) ** power


def alignment_score(image: np.ndarray, points: ArrayLike, K: ArrayLike, T_cam_velo: ArrayLike, *,
                    idt: np.ndarray | None = None, min_depth: float = 0.1) -> float:
    """How well the scan's depth edges line up with the image's edges under ``T_cam_velo``; higher = better.

    image: H×W×3 RGB (or H×W grey) uint8; points: N×3 / N×4 in the LiDAR frame, metres; K: 3×3
    (pixels); T_cam_velo: 4×4, LiDAR → camera, metres. idt: :func:`image_edge_idt` of ``image``, to
    score many calibrations of one frame without recomputing it. Returns a float in [0, 1].
    """
    H, W = _grey(image).shape
    if idt is None:
        idt = image_edge_idt(image)
    elif idt.shape != (H, W):
        raise ValueError(f"idt: shape {idt.shape} does not match the image's {(H, W)}")
    depth = project_inverse_depth(points, K, T_cam_velo, (H, W), min_depth=min_depth)
    weights = depth_edge_weights(depth)
    total = float(weights.sum())
    return float((weights * idt).sum() / total) if total > 0 else 0.0


def frame_scores(frames: Sequence[Frame], calibrations: Sequence[np.ndarray], min_depth: float = 0.1) -> np.ndarray:
    """F×C scores: frame f under calibration c (each 4×4 ``T_cam_velo``, LiDAR → camera, metres).

    Each frame's image edges are computed once for all its calibrations, so comparing C calibrations costs
    little more than one (the IDT dominates).
    """
    scores = np.empty((len(frames), len(calibrations)))
    for f, frame in enumerate(frames):
        idt = image_edge_idt(frame.image)
        for c, T in enumerate(calibrations):
            scores[f, c] = alignment_score(frame.image, frame.points, frame.K, T, idt=idt, min_depth=min_depth)
    return scores
