"""Mutual information of LiDAR reflectance and image intensity, after Pandey, McBride, Savarese and Eustice,
"Automatic Extrinsic Calibration of Vision and Lidar by Maximizing Mutual Information" (JFR 2015).

Where the calibration is right, the reflectance of a surface and its brightness in the camera are
statistically dependent; a wrong calibration pairs points with unrelated pixels. For a candidate
calibration, every LiDAR point near the view is projected and paired with the grey value there (bilinear),
the pairs of all frames are pooled into one joint histogram (``bins`` × ``bins``; reflectance scaled to
[0, 1] by its 99.5th percentile over the frames estimated together, so that a frame's single estimate does
not depend on the window it was read with; grey [0, 255]), and the score is

``MI = Σ p(x, y) log(p(x, y) / (p(x) p(y)))``  (nats)

of the histogram smoothed by a Gaussian kernel of ``bandwidth`` bins — a binned kernel density estimate
in place of Pandey's KDE (Silverman bandwidth); 64 bins, 1 bin wide. A grey value splits its count
linearly between the two nearest bins, so MI is continuous in the pose. Points behind the camera or
outside the image do not count; occlusion between the two viewpoints is ignored, as in the paper.
Returns of reflectance exactly 0 are dropped (KITTI's sensor reports 0 below its intensity resolution,
for a third of its returns). ``max_points`` spreads a fixed budget of points over the frames (every k-th
point of each scan, deterministic): neighbouring points along a ring carry nearly the same pair, and the
cost is linear in the points.

How well it works depends on the scene (bench/results/baselines.json): on the synthetic drives, where
reflectance and albedo are drawn together, it recovers ±2° / ±0.2 m to ~0.1° / 3 cm; on the 10 frames
of the KITTI sample (one street scene) MI's maxima are shallow and the error falls only from ~1.8° /
19 cm to ~1.4° / 17 cm on average. MI is also known to need many varied scans (Pandey et al.).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from regnet_pl.baselines.optimize import (
    CHUNK,
    BaselineResult,
    FrameStack,
    SearchConfig,
    as_transform,
    in_view,
    maximize,
    pad,
)
from regnet_pl.data.frame import DataError, Frame

__all__ = ["SEARCH", "MIFrame", "MIObjective", "estimate", "mutual_information", "prepare"]

BINS = 64
BANDWIDTH = 1.0
MAX_POINTS = 60_000
# Half the edge method's first steps: MI has strong optima far from the truth (a synthetic drive scores
# higher 0.7 m too low), which the grid's 1° / 10 cm first moves reach from ±2° / ±0.2 m; from 0.5° / 5 cm
# it stays in the truth's basin, as Pandey's gradient ascent does.
SEARCH = SearchConfig(rotation_step_deg=0.5, translation_step_m=0.05)
MARGIN_PX = 150.0
MIN_DEPTH_M = 0.5
REFLECTANCE_QUANTILE = 0.995


@dataclass(frozen=True)
class MIFrame:
    """One frame's precomputed data: grey image H×W float32 in [0, 255]; points M×3 float32 (LiDAR
    frame, metres); reflectance M float32 > 0, as the sensor gives it; K 3×3 float64 (pixels)."""

    grey: np.ndarray
    points: np.ndarray
    reflectance: np.ndarray
    K: np.ndarray
    frame_id: str

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.grey.shape[0]), int(self.grey.shape[1])


def prepare(frames: Sequence[Frame]) -> list[MIFrame]:
    """Grey images and the returns of non-zero reflectance of ``frames``, once; frames' ``T_cam_velo`` is not
    used."""
    if len(frames) == 0:
        raise ValueError("frames: the MI baseline needs at least one frame")
    for f in frames:
        if f.points.ndim != 2 or f.points.shape[1] < 4:
            raise DataError(f"frame {f.frame_id}: the MI baseline needs reflectance (N×4 points), "
                            f"got shape {f.points.shape}")
    if not _reflectance_scale([f.points[:, 3] for f in frames]) > 0:
        raise DataError(f"frames {frames[0].frame_id} …: reflectance is zero for almost every point; "
                        f"mutual information needs a reflectance channel")
    out = []
    for f in frames:
        # KITTI's HDL-64 reports 0 for a third of its returns (over half beyond 40 m): intensities below
        # its resolution, whatever the surface. They would pile into one bin and say nothing.
        keep = f.points[:, 3] > 0
        grey = f.image if f.image.ndim == 2 else cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY)
        out.append(MIFrame(grey.astype(np.float32),
                           np.ascontiguousarray(f.points[keep, :3], np.float32), f.points[keep, 3].astype(np.float32),
                           np.asarray(f.K, np.float64), f.frame_id))
    return out


def _reflectance_scale(reflectances: Sequence[np.ndarray]) -> float:
    """The 99.5th percentile of the non-zero reflectances: what maps to the top bin; 0 where there is none."""
    values = np.concatenate(reflectances)
    values = values[values > 0]
    return float(np.quantile(values, REFLECTANCE_QUANTILE)) if len(values) else 0.0


def _kernel(bins: int, bandwidth: float) -> Tensor:
    """bins×bins Gaussian smoothing matrix, rows normalised to 1 (MI normalises the smoothed histogram)."""
    i = torch.arange(bins, dtype=torch.float64)
    G = torch.exp(-0.5 * ((i[:, None] - i[None]) / bandwidth) ** 2)
    return G / G.sum(1, keepdim=True)


def mutual_information(joint: Tensor) -> Tensor:
    """MI (nats) of ``...×X×Y`` joint histograms (any non-negative counts); 0 for an empty histogram."""
    total = joint.sum((-2, -1), keepdim=True)
    p = joint / total.clamp_min(1e-300)

    def plogp(q: Tensor) -> Tensor:
        return torch.where(q > 0, q * torch.log(q.clamp_min(1e-300)), 0.0).sum((-2, -1))

    return plogp(p) - plogp(p.sum(-1, keepdim=True)) - plogp(p.sum(-2, keepdim=True))


class MIObjective:
    """Batched MI of candidate calibrations (C×4×4 → C, nats) over prepared frames.

    Uses the points within ``margin_px`` of the image under ``T_init``, at most ``max_points`` in all.
    """

    def __init__(self, prepared: Sequence[MIFrame], T_init: Tensor | np.ndarray, bins: int = BINS,
                 bandwidth: float | None = BANDWIDTH, max_points: int = MAX_POINTS,
                 margin_px: float = MARGIN_PX, min_depth: float = MIN_DEPTH_M,
                 device: torch.device | str = "cpu") -> None:
        if not (isinstance(bins, int) and bins >= 2):
            raise ValueError(f"bins must be an int >= 2, got {bins!r}")
        if bandwidth is not None and not bandwidth > 0:
            raise ValueError(f"bandwidth must be > 0 bins or None, got {bandwidth!r}")
        if not (isinstance(max_points, int) and max_points >= 1):
            raise ValueError(f"max_points must be an int >= 1, got {max_points!r}")
        T0 = as_transform(T_init)
        self.bins, self.min_depth = bins, min_depth
        self.kernel = None if bandwidth is None else _kernel(bins, bandwidth).to(device)
        keeps = [in_view(f.points, f.K, T0, f.image_size, margin_px, min_depth) for f in prepared]
        n_view = sum(int(k.sum()) for k in keeps)
        if n_view == 0:
            ids = ", ".join(f.frame_id for f in prepared)
            raise DataError(f"frames {ids}: no LiDAR point falls near the image under T_init "
                            f"(is T_init the LiDAR → camera transform?)")
        stride = -(-n_view // max_points)
        idx = [np.flatnonzero(k)[::stride] for k in keeps]
        points = [f.points[i] for f, i in zip(prepared, idx, strict=True)]
        self.stack = FrameStack.build([f.grey for f in prepared], points, [f.K for f in prepared],
                                      [f.frame_id for f in prepared], device)
        top = _reflectance_scale([f.reflectance for f in prepared])
        if not top > 0:
            raise DataError(f"frames {', '.join(f.frame_id for f in prepared)}: no return of non-zero reflectance")
        # reflectance bin times `bins`: the row offset of each point in its candidate's histogram
        self.rows = pad([np.minimum((np.clip(f.reflectance[i] / top, 0, 1) * bins).astype(np.int64), bins - 1) * bins
                         for f, i in zip(prepared, idx, strict=True)], np.int64, device)

    def histograms(self, T: Tensor) -> Tensor:
        """C×bins×bins float64 joint histograms (reflectance × grey) of C×4×4 candidates, unsmoothed."""
        B, C = self.bins, len(T)
        grid = self.stack.grid(T, self.min_depth)
        valid = (grid.abs().amax(2) <= 1).to(torch.float32)
        g = self.stack.sample(grid).mul_(B / 256).sub_(0.5).clamp_(0, B - 1)  # bin centres at integers
        low = g.floor()
        high_weight = g.sub_(low).mul_(valid)  # at the top bin g - low = 0: its upper neighbour gets 0
        offset = (torch.arange(C, dtype=torch.int64, device=g.device) * (B * B))[None, :, None]
        index = (offset + self.rows[:, None]).add_(low.to(torch.int64)).view(-1)
        # one spare bin: the upper neighbour of the very last bin, which only ever receives weight 0
        counts = torch.zeros(C * B * B + 1, dtype=torch.float32, device=g.device)
        counts.index_add_(0, index, valid.sub_(high_weight).view(-1))
        counts.index_add_(0, index.add_(1), high_weight.view(-1))
        return counts[:-1].view(C, B, B).double()

    def __call__(self, T: Tensor) -> Tensor:
        """C float64 MI values (nats) for C×4×4 candidates (LiDAR → camera)."""
        chunk = max(1, CHUNK // self.stack.n_points)
        out = []
        for start in range(0, len(T), chunk):
            H = self.histograms(T[start:start + chunk])
            if self.kernel is not None:
                H = self.kernel @ H @ self.kernel.T
            out.append(mutual_information(H).cpu())
        return torch.cat(out)


def estimate(frames: Sequence[Frame] | Sequence[MIFrame], T_init: Tensor | np.ndarray,
             search: SearchConfig = SEARCH, bins: int = BINS, bandwidth: float | None = BANDWIDTH,
             max_points: int = MAX_POINTS, device: torch.device | str = "cpu") -> BaselineResult:
    """MI calibration of ``frames`` (one rig) from ``T_init`` (4×4, LiDAR → camera, metres).

    frames: Frames, or the output of :func:`prepare` to reuse the per-frame work across estimates.
    device: where candidates are scored (e.g. "cuda"); the search itself runs on the CPU.
    """
    if all(isinstance(f, Frame) for f in frames):
        frames = prepare(frames)
    elif not all(isinstance(f, MIFrame) for f in frames):
        raise TypeError(f"frames: expected Frames or MIFrames from mi.prepare, got "
                        f"{sorted({type(f).__name__ for f in frames})}")
    return maximize(MIObjective(frames, T_init, bins, bandwidth, max_points, device=device), T_init, search)
