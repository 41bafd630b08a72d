"""Edge alignment, after Levinson & Thrun, "Automatic Online Calibration of Cameras and Lasers" (RSS 2013).

The image's edges should coincide with the scan's depth discontinuities. Per frame f:

* LiDAR side (:func:`ring_weights`; independent of the calibration, so computed once): Levinson's
  ``X_i = max(r_{i-1} - r_i, r_{i+1} - r_i, 0) ** γ`` with the ranges r (metres) of the point's two
  neighbours along its laser ring and γ = 0.5. Only the near side of a discontinuity gets weight — the
  silhouette point, which lies on an image edge. Gaps below ``min_gap`` (1 m,
  :data:`regnet_pl.alignment.MIN_GAP_M`) are set to 0: range noise and sloped surfaces, not edges; what is
  left is ~2 % of a KITTI scan (~3.5 % with the vertical neighbours below, the default).
  Extension (``vertical=True``, the default): the points of nearest azimuth in the rings just above and
  below are neighbours too, with a gap that must also exceed ``relative_gap`` (0.3) × the range, which
  the ground between two rings does not. Along-ring neighbours only see silhouettes that cut the rings —
  vertical ones; the horizontal ones (car roofs, tops of walls) lie between rings, and without them pitch
  and height are barely constrained where the silhouettes are mostly vertical. On the synthetic streets
  (trunks, poles, car sides) the along-ring score peaks 0.4° off in pitch and 0.2 m off in height;
  with vertical neighbours within 0.25° / 2.5 cm on every axis, and on the KITTI sample as before.
* Image side: :func:`regnet_pl.alignment.image_edge_idt`, Levinson's inverse distance transform
  ``D = α E + (1 - α) max E γ_D^d`` of the grey image's edge magnitude E (α = 1/3, γ_D = 0.9 per pixel).
* Score ``J = Σ_f Σ_i X_i D_f(project(p_i)) / Σ_f Σ_i X_i`` over the edge points near the view of the
  initial calibration: Levinson's J divided by a constant of the search, in [0, 1]. D is sampled
  bilinearly, so J is continuous in the pose. No z-buffer, as in the paper.

Rings come from the scan order when the scan is stored ring by ring, as KITTI's ``.bin`` files and the
synthetic scans are (consecutive points a fraction of a degree apart in azimuth and elevation; a new ring
where the azimuth wraps). Otherwise (an unordered cloud) points are binned by elevation
(``ring_spacing_deg``) and sorted by azimuth — an approximation: a bin may hold two lasers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from regnet_pl.alignment import ALPHA, GAMMA, MIN_GAP_M, POWER, image_edge_idt
from regnet_pl.baselines.optimize import (
    CHUNK,
    DEFAULT_SEARCH,
    BaselineResult,
    FrameStack,
    SearchConfig,
    as_transform,
    in_view,
    maximize,
    pad,
)
from regnet_pl.data.frame import DataError, Frame

__all__ = ["SEARCH", "EdgeFrame", "EdgeObjective", "estimate", "prepare", "ring_labels", "ring_weights"]

RING_SPACING_DEG = 0.4  # elevation bands of an unordered scan (an HDL-64's spacing)
RELATIVE_GAP = 0.3  # a vertical gap must also be this fraction of the range: ground rings are not edges
MAX_AZIMUTH_GAP_DEG = 0.5  # a vertical neighbour is a point of the adjacent ring within this azimuth
SEARCH = DEFAULT_SEARCH
MARGIN_PX = 150.0  # points this far outside the image under T_init are kept: the search may bring them in
MIN_DEPTH_M = 0.5


def _ordered(az: np.ndarray, el: np.ndarray) -> bool:
    """Whether consecutive points are ring neighbours (a scan stored ring by ring)."""
    if len(az) < 3:
        return False
    step = np.abs((np.diff(az) + math.pi) % (2 * math.pi) - math.pi)
    return bool(np.median(step) < math.radians(1.0) and np.median(np.abs(np.diff(el))) < math.radians(0.1))


def ring_labels(points: np.ndarray, ring_spacing_deg: float = RING_SPACING_DEG) -> np.ndarray:
    """N int64 ring labels of the points (N×3+, LiDAR frame, metres); see the module docstring."""
    x, y, z = (points[:, i].astype(np.float64) for i in range(3))
    az = np.arctan2(y, x)
    el = np.arctan2(z, np.hypot(x, y))
    if _ordered(az, el):
        return np.concatenate([[0], np.cumsum(np.abs(np.diff(az)) > math.pi)])
    return np.floor(el / math.radians(ring_spacing_deg)).astype(np.int64)


def _nearest(keys: np.ndarray, query: np.ndarray, tolerance: float) -> np.ndarray:
    """Position in the sorted ``keys`` nearest to each query, or -1 where none is within ``tolerance``."""
    j = np.clip(np.searchsorted(keys, query), 1, len(keys) - 1)
    j = np.where(np.abs(keys[j - 1] - query) <= np.abs(keys[j] - query), j - 1, j)
    return np.where(np.abs(keys[j] - query) <= tolerance, j, -1)


def ring_weights(points: np.ndarray, power: float = POWER, min_gap: float = MIN_GAP_M,
                 vertical: bool = True, relative_gap: float = RELATIVE_GAP,
                 ring_spacing_deg: float = RING_SPACING_DEG) -> np.ndarray:
    """Depth-discontinuity weight of every point (N float64; 0 off the discontinuities).

    points: N×3+ in the LiDAR frame, metres. ``X = gap ** power`` with the gap (metres) to the farthest
    neighbour: the previous and next point along the ring (Levinson's) and, with ``vertical``, the points
    of nearest azimuth in the rings just above and below (see the module docstring). A ring gap counts
    from ``min_gap``, a vertical one from ``max(min_gap, relative_gap · range)``.
    """
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points: expected N×3 or N×4, got shape {points.shape}")
    if len(points) < 2:  # no neighbour, no discontinuity: the frame has nothing to align (it keeps its start)
        return np.zeros(len(points))
    xyz = points[:, :3].astype(np.float64)
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    r = np.linalg.norm(xyz, axis=1)
    ring = ring_labels(points, ring_spacing_deg)
    gap = np.zeros(len(r))

    def offer(i: np.ndarray, j: np.ndarray, threshold: np.ndarray | float) -> None:
        """Neighbour j of point i (index arrays, i without repeats): keep the larger qualifying gap."""
        g = r[j] - r[i]
        gap[i] = np.maximum(gap[i], np.where(g >= threshold, g, 0.0))

    order = np.lexsort((az, ring))  # ring by ring, each by azimuth
    same = ring[order[1:]] == ring[order[:-1]]
    before, after = order[:-1][same], order[1:][same]
    offer(before, after, min_gap)
    offer(after, before, min_gap)
    if vertical:
        # rings ranked by mean elevation; key = rank · 8 + azimuth + π sorts ring by ring, then by azimuth
        _, inverse = np.unique(ring, return_inverse=True)
        el = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
        rank = np.argsort(np.argsort(np.bincount(inverse, el) / np.bincount(inverse)))[inverse]
        key = rank * 8.0 + az + math.pi
        by_key = np.argsort(key, kind="stable")
        threshold = np.maximum(min_gap, relative_gap * r)
        for shift in (8.0, -8.0):  # the ring above, the ring below
            j = _nearest(key[by_key], key + shift, math.radians(MAX_AZIMUTH_GAP_DEG))
            i = np.flatnonzero(j >= 0)
            offer(i, by_key[j[i]], threshold[i])
    return gap ** power


@dataclass(frozen=True)
class EdgeFrame:
    """One frame's precomputed edge data (both parts independent of the calibration).

    idt: H×W float32 inverse distance transform of the image's edges; points: M×3 float32 depth-edge
    points (LiDAR frame, metres); weights: M float32 ``X_i``; K: 3×3 float64 (pixels).
    """

    idt: np.ndarray
    points: np.ndarray
    weights: np.ndarray
    K: np.ndarray
    frame_id: str

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.idt.shape[0]), int(self.idt.shape[1])


def prepare(frames: Sequence[Frame], *, alpha: float = ALPHA, gamma: float = GAMMA, power: float = POWER,
            min_gap: float = MIN_GAP_M, vertical: bool = True) -> list[EdgeFrame]:
    """Image IDTs and LiDAR depth-edge weights of ``frames``, once; reuse them for every estimate on them.

    See :func:`regnet_pl.alignment.image_edge_idt` (alpha, gamma) and :func:`ring_weights` (power,
    min_gap, vertical; ``vertical=False`` is Levinson's along-ring weighting alone). Frames' ``T_cam_velo``
    is not used. ~0.1 s per KITTI frame on one core.
    """
    if len(frames) == 0:
        raise ValueError("frames: the edge baseline needs at least one frame")
    out = []
    for f in frames:
        w = ring_weights(f.points, power, min_gap, vertical)
        keep = w > 0
        out.append(EdgeFrame(image_edge_idt(f.image, alpha, gamma),
                             np.ascontiguousarray(f.points[keep, :3], np.float32), w[keep].astype(np.float32),
                             np.asarray(f.K, np.float64), f.frame_id))
    return out


class EdgeObjective:
    """Batched edge score J of candidate calibrations (C×4×4 → C) over prepared frames.

    Keeps the edge points that project within ``margin_px`` pixels of the image under ``T_init`` and in
    front of ``min_depth`` metres; J is normalised by their total weight.
    """

    def __init__(self, prepared: Sequence[EdgeFrame], T_init: Tensor | np.ndarray,
                 margin_px: float = MARGIN_PX, min_depth: float = MIN_DEPTH_M,
                 device: torch.device | str = "cpu") -> None:
        T0 = as_transform(T_init)
        self.min_depth = min_depth
        keeps = [in_view(f.points, f.K, T0, f.image_size, margin_px, min_depth) for f in prepared]
        points = [f.points[k] for f, k in zip(prepared, keeps, strict=True)]
        weights = [f.weights[k] for f, k in zip(prepared, keeps, strict=True)]
        self.total = float(sum(w.astype(np.float64).sum() for w in weights))
        if self.total == 0:
            ids = ", ".join(f.frame_id for f in prepared)
            raise DataError(f"frames {ids}: no LiDAR depth edge falls near the image under T_init; the edge "
                            f"baseline has nothing to align (is T_init the LiDAR → camera transform?)")
        self.stack = FrameStack.build([f.idt for f in prepared], points, [f.K for f in prepared],
                                      [f.frame_id for f in prepared], device)
        self.weights = pad(weights, np.float32, device)

    def __call__(self, T: Tensor) -> Tensor:
        """C float64 scores for C×4×4 candidates (LiDAR → camera)."""
        chunk = max(1, CHUNK // self.stack.n_points)
        out = []
        for start in range(0, len(T), chunk):
            values = self.stack.sample(self.stack.grid(T[start:start + chunk], self.min_depth))
            out.append(torch.einsum("fcn,fn->c", values, self.weights).double().cpu() / self.total)
        return torch.cat(out)


def estimate(frames: Sequence[Frame] | Sequence[EdgeFrame], T_init: Tensor | np.ndarray,
             search: SearchConfig = SEARCH, margin_px: float = MARGIN_PX,
             device: torch.device | str = "cpu") -> BaselineResult:
    """Edge-alignment calibration of ``frames`` (one rig) from ``T_init`` (4×4, LiDAR → camera, metres).

    frames: Frames, or the output of :func:`prepare` to reuse the per-frame work across estimates.
    device: where candidates are scored (e.g. "cuda"); the search itself runs on the CPU.
    Maximises J (see the module docstring) with :func:`regnet_pl.baselines.optimize.maximize`.
    """
    if all(isinstance(f, Frame) for f in frames):
        frames = prepare(frames)
    elif not all(isinstance(f, EdgeFrame) for f in frames):
        raise TypeError(f"frames: expected Frames or EdgeFrames from edge.prepare, got "
                        f"{sorted({type(f).__name__ for f in frames})}")
    return maximize(EdgeObjective(frames, T_init, margin_px, device=device), T_init, search)
