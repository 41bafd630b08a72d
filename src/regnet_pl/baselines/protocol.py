"""The classical baselines over whole test sequences, in windows: the runner behind ``regnet evaluate``.

A sequence's frames are split into windows of at most ``window`` consecutive frames, as equal in size as
possible (:func:`split_windows`: 23 frames, window 10 → 8, 8, 7). Each window is loaded and prepared
(:func:`regnet_pl.baselines.prepare`, the expensive per-frame part) once, and then serves every pass:

* single: every frame calibrated on its own from its own start (``estimate`` on one frame);
* joint: the window's frames calibrated together from one start (``estimate`` on all of them), the
  multi-frame use the methods are made for.

The starts come from the caller, per window and pass (:data:`Starts`): ``H_gt · φ_p`` for the baselines
themselves, the cascade's estimates for a refinement. An estimate that finds nothing to align (no LiDAR
edge or point near the image under its start, :class:`~regnet_pl.data.frame.DataError`) keeps its start,
as a calibration that cannot be corrected stays as it is; :attr:`WindowRun.kept_start` counts them.
Transforms are ``T_cam_velo``-like: LiDAR → camera, metres, float64.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from regnet_pl import baselines
from regnet_pl.baselines.optimize import SearchConfig
from regnet_pl.data.frame import DataError, Frame, FrameSource

__all__ = ["DEFAULT_WINDOW", "Starts", "Window", "WindowRun", "run_windows", "split_windows"]

DEFAULT_WINDOW = 10


@dataclass(frozen=True)
class Window:
    """Consecutive frames of one sequence: ``frames`` indexes all sequences' frames concatenated in order;
    ``sequence`` is the index of the source, ``index`` the window's among all windows."""

    sequence: int
    index: int
    frames: range


# (window, its frames) → (P×B×4×4 start of every frame on its own, P×4×4 start of the joint estimate)
Starts = Callable[[Window, Sequence[Frame]], tuple[Tensor, Tensor]]


def split_windows(lengths: Sequence[int], window: int) -> list[Window]:
    """Windows of at most ``window`` frames over sequences of ``lengths`` frames, balanced per sequence."""
    if not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be a positive number of frames, got {window!r}")
    out: list[Window] = []
    offset = 0
    for q, n in enumerate(lengths):
        count = -(-n // window)
        for part in np.array_split(np.arange(offset, offset + n), count) if n else []:
            out.append(Window(q, len(out), range(int(part[0]), int(part[-1]) + 1)))
        offset += n
    return out


@dataclass
class WindowRun:
    """Raw results of :func:`run_windows` (CPU, float64) over F frames in W windows, P passes.

    T_single: P×F×4×4 single-frame estimates; T_joint: P×W×4×4 joint estimates; T_gt: F×4×4 the frames'
    own calibration; sequence: F source indices. seconds: summed wall-clock seconds of ``prepare`` (once
    per frame), of the single and of the joint estimates. kept_start: estimates that found nothing to
    align, per kind. overlay_frames: a few (frame index, Frame) pairs for the overlay plots.
    """

    T_single: Tensor
    T_joint: Tensor
    T_gt: Tensor
    sequence: Tensor
    windows: list[Window]
    seconds: dict[str, float]
    kept_start: dict[str, int]
    overlay_frames: list[tuple[int, Frame]]
    wall_seconds: float

    def joint_per_frame(self) -> Tensor:
        """P×F×4×4: every frame given its window's joint estimate."""
        owner = torch.empty(self.T_gt.shape[0], dtype=torch.long)
        for w in self.windows:
            owner[w.frames.start:w.frames.stop] = w.index
        return self.T_joint[:, owner]


def _estimate(method: str, frames: Sequence, T_init: Tensor, search: SearchConfig | None,
              options: dict[str, object]) -> tuple[Tensor, float, bool]:
    """(4×4 estimate, seconds, whether the start was kept because there was nothing to align)."""
    t0 = time.perf_counter()
    try:
        T_hat = torch.from_numpy(baselines.estimate(method, frames, T_init, search, **options).T_hat)
        kept = False
    except DataError:
        T_hat, kept = T_init.double(), True
    return T_hat, time.perf_counter() - t0, kept


def run_windows(method: str, sources: Sequence[FrameSource], starts: Starts, passes: int,
                window: int = DEFAULT_WINDOW, search: SearchConfig | None = None, progress: bool = True,
                overlay_frames: int = 0, desc: str | None = None, **options: object) -> WindowRun:
    """Single and joint estimates of ``method`` for every window of ``sources`` and each of ``passes``.

    search: None for the method's default; options go to the method's ``estimate`` (e.g. ``device``).
    """
    windows = split_windows([len(s) for s in sources], window)
    F = sum(len(s) for s in sources)
    if F == 0:
        raise DataError("the test sequences hold no frames")
    T_single = torch.empty(passes, F, 4, 4, dtype=torch.float64)
    T_joint = torch.empty(passes, len(windows), 4, 4, dtype=torch.float64)
    T_gt = torch.empty(F, 4, 4, dtype=torch.float64)
    sequence = torch.empty(F, dtype=torch.long)
    seconds = dict.fromkeys(("prepare", "single", "joint"), 0.0)
    kept = dict.fromkeys(("single", "joint"), 0)
    overlays: list[tuple[int, Frame]] = []
    first = [0, *np.cumsum([len(s) for s in sources]).tolist()]
    t_start = time.perf_counter()
    with tqdm(total=passes * F, desc=desc or f"baseline {method}", unit="frame", disable=not progress) as bar:
        for w in windows:
            source = sources[w.sequence]
            frames = [source[i - first[w.sequence]] for i in w.frames]
            overlays += list(zip(w.frames, frames, strict=True))[: max(0, overlay_frames - len(overlays))]
            t0 = time.perf_counter()
            prepared = baselines.prepare(method, frames)
            seconds["prepare"] += time.perf_counter() - t0
            T_gt[w.frames.start:w.frames.stop] = torch.from_numpy(np.stack([f.T_cam_velo for f in frames]))
            sequence[w.frames.start:w.frames.stop] = w.sequence
            single_init, joint_init = starts(w, frames)
            for p in range(passes):
                for b, (i, entry) in enumerate(zip(w.frames, prepared, strict=True)):
                    T_single[p, i], s, k = _estimate(method, [entry], single_init[p, b], search, options)
                    seconds["single"] += s
                    kept["single"] += k
                T_joint[p, w.index], s, k = _estimate(method, prepared, joint_init[p], search, options)
                seconds["joint"] += s
                kept["joint"] += k
                bar.update(len(frames))
    return WindowRun(T_single, T_joint, T_gt, sequence, windows, seconds, kept, overlays,
                     time.perf_counter() - t_start)
