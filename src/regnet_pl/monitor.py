"""``regnet monitor``: watch a rig's calibration online and flag when it drifts out of tolerance.

The paper's "monitor and correct calibration errors online" (Sec. I; the two-network online scenario of
Sec. IV-C, the moving average or sliding window filter of Sec. V): frames are streamed in order
through the online cascade (``conf/cascade/online.yaml``, the two smallest experts) from one initial
calibration H_init (``--init``; default: the data folder's own), and a sliding-window filter
(:class:`regnet_pl.filtering.OnlineFilter`: a moving average by default, or a sliding median) combines the
last ``window`` per-frame estimates into the current calibration Ĥ. Its estimated decalibration of H_init,
``φ̄ = inverse(Ĥ) · H_init`` (LiDAR frame), is compared with the tolerance: once the window is full
(``warmup`` frames, default ``window``), a geodesic angle above ``tolerance_deg`` or a translation norm
above ``tolerance_m`` is a decalibration. The command then logs (on stderr)::

    DECALIBRATION frame 57 (drive/0000000057): 1.300° / 0.1200 m exceeds tolerance 0.5° / 0.05 m

and, should the estimate come back within ``clear_fraction`` (default 0.8) of both tolerances, ``back within
tolerance at frame N``: the margin keeps an estimate that hovers at the tolerance one flag. Exit status: 0 =
within tolerance throughout, 3 = a decalibration was flagged, 2 = bad input. Frame numbers are indices in the data
folder. A frame with fewer than ``min_points`` LiDAR points in the image under H_init (as in ``regnet calibrate``),
or whose estimate is not finite (a network with NaN weights), is left out of the filter and of the warm-up,
said so on its line and in the CSV, and counted in a warning at the end; when every frame is left out, nothing
was monitored and the command fails (exit 2): a frame without points would otherwise be read as a drift. So is
a frame that cannot be read (its problem in the CSV's ``problem`` column): one bad file of a long recording does
not end the monitoring, unless none of the first ``max(warmup, 10)`` frames can be read.

Each flag is cross-checked without ground truth: the ``check_frames`` frames from the flagged one on (default
5; fewer if the recording ends first, a frame cannot be read or the monitor flags again) are scored with the
edge alignment of :func:`regnet_pl.calibrate.compare_alignment` under H_init and under the estimate after the last
of them, and a second line gives the verdict::

      edge alignment of frames 4-8 (after the flag): initial 0.276 -> estimate 0.217 (-21.1 %, higher on 0
      of 5 frames): worse; the images do not support the flag: suspect the cascade (trained on other
      data?) before the rig

Frames from the flag on, because a knock happened before the flag, so those frames all see the new
calibration; the window before it mixes both. Of them, those left out of the filter are not scored (the line says
how many): a frame without points in view scores 0 under both calibrations. A cascade that does not know the
rig (trained on another one, or on synthetic drives) flags a calibration that is fine; this line says so. It is
evidence, not ground truth (see :mod:`regnet_pl.calibrate`: below ~1° / 5 cm it is ``inconclusive``), so the exit
status stays 3.

``--inject-step FRAME ROLL PITCH YAW X Y Z`` (degrees, metres) is for demos and tests: from frame FRAME on
the LiDAR is moved by φ (:class:`StepDecalibration`), i.e. its points become ``φ · p``, so that the true
calibration becomes ``H · φ⁻¹`` while the monitor keeps projecting with H_init = H — a knock to the sensor
half-way through a drive. A monitor that works reports φ̄ ≈ φ once the window has passed the step.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import sys
import time
import warnings
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from regnet_pl.calibrate import (
    AXES,
    add_recording_arguments,
    alignment_line,
    compare_alignment,
    load_frames,
    open_recording,
    read_calibration,
    refusal,
    select_frames,
    transform_from_params,
)
from regnet_pl.cascade import Cascade
from regnet_pl.data.crop import CropWindow
from regnet_pl.data.distortion import Distortion, Undistorter
from regnet_pl.data.files import (
    atomic_write_text,
    check_camera,
    check_intrinsics,
    check_output_path,
    check_point_file_sizes,
    check_point_layout,
    check_rigid,
    written_path,
)
from regnet_pl.data.frame import DataError, Frame
from regnet_pl.data.rig import T_CAM_VELO_HINT, calibration_problems, check_not_source, input_calibration_files
from regnet_pl.exits import program, terminated_as_exit
from regnet_pl.filtering import METHODS, OnlineFilter
from regnet_pl.geometry import pose_error, rotation_angle, se3_inverse, se3_to_params
from regnet_pl.projection import MIN_POINTS_IN_VIEW
from regnet_pl.runtime import resolve_device, set_threads

__all__ = ["EXIT_FLAGGED", "EXIT_OK", "MonitorStep", "OnlineMonitor", "StepDecalibration", "main", "monitor",
           "stream"]

EXIT_OK = 0
EXIT_FLAGGED = 3
CHECK_FRAMES = 5
# a flag clears once the filtered estimate is back within this fraction of both tolerances
CLEAR_FRACTION = 0.8
# a recording none of whose first max(warmup, this) frames can be read is refused, not monitored frame by frame
BAD_FRAMES_FIRST = 10
_VERDICT_NOTE = {
    "better": "the images support the flag",
    "worse": "the images do not support the flag: suspect the cascade (trained on other data?) before the rig",
}


class StepDecalibration:
    """``source`` with its LiDAR moved by φ (4×4, LiDAR frame) from frame ``start`` on.

    Frames from ``start`` carry the points ``φ · p`` and, as their (true) ``T_cam_velo``, ``H · φ⁻¹``; the
    source's own ``T_cam_velo`` (the calibration before the knock) is unchanged. A FrameSource itself.
    """

    def __init__(self, source: Any, start: int, phi: np.ndarray) -> None:
        if not 0 <= start < len(source):
            raise ValueError(
                f"--inject-step frame must be in 0..{len(source) - 1} (the data has {len(source)} "
                f"frames), got {start}"
            )
        self.source = source
        self.start = int(start)
        self.phi = check_rigid(phi, "step decalibration")
        self.name = f"{source.name} (step at frame {start})"
        self.K, self.T_cam_velo, self.image_size = source.K, source.T_cam_velo, source.image_size
        self.camera_frame: str = source.camera_frame

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int) -> Frame:
        frame = self.source[index]
        if index % len(self) < self.start:
            return frame
        points = frame.points.copy()
        R, t = self.phi[:3, :3], self.phi[:3, 3]
        points[:, :3] = (points[:, :3].astype(np.float64) @ R.T + t).astype(np.float32)
        return Frame(frame.image, points, frame.K, frame.T_cam_velo @ np.linalg.inv(self.phi), frame.frame_id)


@dataclass
class MonitorStep:
    """The monitor's state after one frame (transforms T_cam_velo, LiDAR → camera, metres, float64).

    decalibration: φ̄ of H_init as (roll, pitch, yaw °, x, y, z m); angle_deg / translation_m: its geodesic
    angle and translation norm. warm: the window is full (only then can it be flagged). T_true: the frame's
    own T_cam_velo (the truth where it is known, e.g. with :class:`StepDecalibration`). estimate_finite:
    whether the cascade's estimate T_frame is finite. points_in_view: LiDAR points in the image under H_init.
    used: finite, with at least ``min_points`` points in view; a frame not used is left out of the filter and
    does not count towards the warm-up. problem: why the frame could not be read (:meth:`OnlineMonitor.skip`),
    else "". exceeded: the flag, raised once warm when the estimate goes beyond a tolerance (``beyond``) and held
    until it is back within ``clear_fraction`` of both.
    """

    position: int
    index: int
    frame_id: str
    T_frame: np.ndarray
    T_filtered: np.ndarray
    T_true: np.ndarray
    decalibration: np.ndarray
    angle_deg: float
    translation_m: float
    warm: bool
    exceeded: bool
    estimate_finite: bool = True
    points_in_view: int = -1
    used: bool = True
    problem: str = ""
    beyond: bool = False  # the estimate is beyond a tolerance; exceeded (the flag) stays until it is well inside


class OnlineMonitor:
    """The filter of ``regnet monitor``, fed frames as they arrive: for a live rig (a ROS callback, a driver
    loop) as for a recording.

    :meth:`update` takes :class:`~regnet_pl.data.frame.Frame` s already cropped to ``cascade.crop`` (as the
    data sources give them, ``open_source(path, crop=cascade.crop)``); :meth:`push` takes the camera's full
    image and the scan as they come and makes such a frame with :meth:`frame`. Both return one
    :class:`MonitorStep` per frame: ``exceeded`` is the flag (once ``warm``). A frame that cannot be used
    raises a DataError naming it and leaves the monitor as it was; :meth:`skip` then records it as left out,
    as ``regnet monitor`` does, if the caller wants its positions to count every frame. The flag's
    edge-alignment cross-check (:func:`regnet_pl.calibrate.compare_alignment` on the frames after it) and the
    log lines are :func:`monitor`'s; a live caller keeps the frames of :meth:`frame` if it wants the check.

    T_init: the calibration being watched, 4×4 LiDAR → camera (metres). K: 3×3 intrinsics of the camera's
    full image (pixels), image_size its (height, width) and distortion its lens distortion (None: pinhole
    images), for :meth:`frame` only (image_size: default the first frame's). The other arguments as for
    ``regnet monitor``.
    """

    def __init__(self, cascade: Cascade, T_init: np.ndarray, *, K: np.ndarray | None = None,
                 image_size: tuple[int, int] | None = None, distortion: Distortion | None = None,
                 window: int = 20, tolerance_deg: float = 0.5, tolerance_m: float = 0.05, method: str = "mean",
                 warmup: int | None = None, min_points: int = MIN_POINTS_IN_VIEW,
                 clear_fraction: float = CLEAR_FRACTION) -> None:
        # named as arguments and as options: the same checks serve the API and regnet monitor
        if method not in METHODS:
            raise ValueError(f"method (--filter) must be one of {METHODS}, got {method!r}")
        if not (tolerance_deg >= 0 and tolerance_m >= 0):
            raise ValueError(f"tolerances must be >= 0, got {tolerance_deg}° / {tolerance_m} m")
        if min_points < 0:
            raise ValueError(f"min_points (--min-points) must be >= 0, got {min_points}")
        if not 0 < clear_fraction <= 1:
            raise ValueError(f"clear_fraction (--clear-fraction) must be in (0, 1], got {clear_fraction}")
        if not (isinstance(window, int | np.integer) and window >= 1):
            raise ValueError(f"window (--window) must be >= 1 frame, got {window!r}")
        warmup = window if warmup is None else warmup
        if warmup < 1:
            raise ValueError(f"warmup (--warmup) must be >= 1 frame, got {warmup}")
        self.cascade = cascade
        self.K = None if K is None else check_intrinsics(K, "OnlineMonitor")
        self.image_size: tuple[int, int] | None = None
        if image_size is not None:
            self.image_size = (int(image_size[0]), int(image_size[1]))
            if self.K is not None:
                check_camera(self.K, self.image_size, "OnlineMonitor", "image_size")
        if distortion is not None and not isinstance(distortion, Distortion):
            raise TypeError(f"distortion: expected a regnet_pl.data.distortion.Distortion(model, coefficients), got "
                            f"{distortion!r}")
        # checked now: a bad one found by frame() would refuse every frame as if each frame were bad
        self.distortion = None if distortion is None else Distortion.parse(
            distortion.model, list(distortion.coefficients), "OnlineMonitor: distortion")
        self._undistort: Undistorter | None = None  # made for the image size, with the first frame
        self.T_init = check_rigid(T_init, "initial calibration")
        self.tolerance_deg, self.tolerance_m = tolerance_deg, tolerance_m
        self.warmup, self.min_points, self.clear_fraction = warmup, min_points, clear_fraction
        self._flagged = False
        self._T0 = torch.from_numpy(self.T_init)
        self._filter = OnlineFilter(self._T0, window, method)
        self.position = 0  # frames seen
        self._used = 0  # of them, frames used by the filter (finite estimate, enough points in view)

    def update(self, frames: Sequence[Frame], indices: Sequence[int] | None = None) -> list[MonitorStep]:
        """One step per frame, in order, run as one batch; ``indices``: their numbers in a recording (default:
        their positions in the stream)."""
        if not frames:
            return []
        indices = list(range(self.position, self.position + len(frames)) if indices is None else indices)
        if len(indices) != len(frames) or not all(isinstance(i, (int, np.integer)) for i in indices):
            raise ValueError(f"indices: expected {len(frames)} integers, one per frame, got {indices!r}")
        # everything that can fail comes before the filter and the counters change
        # no warning: a frame with too few points in view is said so on its line and left out
        result = self.cascade.run_frames(frames, self._T0, warn=False)
        T_frame, in_view = result.final, result.points_in_view
        finite = torch.isfinite(T_frame).all(dim=-1).all(dim=-1).tolist()
        used = [ok and n >= self.min_points for ok, n in zip(finite, in_view, strict=True)]
        # the filter leaves out a non-finite estimate: so is one from a frame with nothing to match
        T_filtered = self._filter.update(torch.where(torch.tensor(used)[:, None, None], T_frame, torch.nan))
        steps = []
        for k, (index, frame) in enumerate(zip(indices, frames, strict=True)):
            self._used += used[k]
            steps.append(self._step(int(index), frame.frame_id, T_frame[k].numpy(), T_filtered[k], frame.T_cam_velo,
                                    finite[k], in_view[k], used[k]))
        return steps

    def skip(self, frame_id: str, problem: str, index: int | None = None) -> MonitorStep:
        """A step for a frame that could not be read (``problem`` says why): left out like a frame without points,
        the filter and the warm-up as they were. What ``regnet monitor`` does with a bad frame of a recording."""
        T_filtered = self._filter.update(torch.full((1, 4, 4), torch.nan, dtype=torch.float64))[0]
        nan = np.full((4, 4), np.nan)
        return self._step(self.position if index is None else int(index), frame_id, nan, T_filtered, nan, True, 0,
                          False, problem)

    def _step(self, index: int, frame_id: str, T_frame: np.ndarray, T_filtered: Tensor, T_true: np.ndarray,
              finite: bool, in_view: int, used: bool, problem: str = "") -> MonitorStep:
        """The step of the next position, from the filter's output after it (4×4)."""
        phi = se3_inverse(T_filtered) @ self._T0
        params = se3_to_params(phi).numpy().copy()
        params[:3] = np.degrees(params[:3])
        angle = float(torch.rad2deg(rotation_angle(phi[:3, :3])))
        norm = float(phi[:3, 3].norm())
        # a NaN comparison is False: without the count a broken network would read "ok" forever
        warm = self._used >= self.warmup
        over = angle > self.tolerance_deg or norm > self.tolerance_m
        # hysteresis: a flag clears only well inside both tolerances, so an estimate that hovers at the tolerance
        # (a knock of about its size, seen through the frames' noise) is one flag, not one per crossing
        inside = angle <= self.clear_fraction * self.tolerance_deg and norm <= self.clear_fraction * self.tolerance_m
        exceeded = self._flagged = warm and (over or (self._flagged and not inside))
        step = MonitorStep(self.position, index, frame_id, T_frame, T_filtered.numpy(), T_true, params, angle, norm,
                           warm, exceeded, finite, in_view, used, problem, warm and over)
        self.position += 1
        return step

    def frame(self, image: np.ndarray, points: np.ndarray, frame_id: str | None = None) -> Frame:
        """A live frame as the data sources make it: ``image`` H×W×3 uint8 RGB, the camera's full image
        (OpenCV and cv_bridge give BGR: convert it), undistorted if the monitor has a distortion, cropped to
        the cascade's crop (centred, bottom-aligned) with K shifted to match; ``points`` N×3 or N×4 float
        (x, y, z[, reflectance]) in the LiDAR frame, metres, of which the non-finite ones (the missing returns of
        an organised cloud) are dropped. Its ``T_cam_velo`` is T_init. A DataError names the frame if it cannot
        be used."""
        if self.K is None:
            raise ValueError("OnlineMonitor.frame: give the camera's intrinsics K (of the full image)")
        name = frame_id or f"live/{self.position:06d}"
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise DataError(f"{name}: the image must be H×W×3 uint8 RGB, got {image.dtype} {image.shape}")
        size = (int(image.shape[0]), int(image.shape[1]))
        if self.image_size is None:
            check_camera(self.K, size, name, "the first frame")
        elif size != self.image_size:
            raise DataError(f"{name}: the image is {size[0]}x{size[1]} (height x width), but K is for "
                            f"{self.image_size[0]}x{self.image_size[1]}")
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] not in (3, 4) or not np.issubdtype(points.dtype, np.floating):
            raise DataError(f"{name}: the points must be N×3 or N×4 floats (x, y, z[, reflectance], metres), got "
                            f"{points.dtype} {points.shape}")
        if not np.isfinite(points).all():  # the Frame contract: finite (a per-point mask only when needed)
            points = points[np.isfinite(points).all(axis=1)]
        points = points.astype(np.float32)
        if len(points) == 0:
            raise DataError(f"{name}: empty scan (no finite points)")
        check_point_layout(points, name)  # a scan in millimetres would read as a decalibration
        if points.shape[1] == 3:  # the Frame contract: N×4 (the experts do not use the reflectance)
            points = np.concatenate([points, np.zeros((len(points), 1), np.float32)], axis=1)
        if self.distortion is not None:
            if self._undistort is None or self._undistort.image_size != size:  # a refused first frame's size
                self._undistort = Undistorter(self.K, self.distortion, size, "OnlineMonitor")
            image = self._undistort(image)
        K = self.K
        if self.cascade.crop is not None:
            window = CropWindow.fit(size, self.cascade.crop, name)
            image, K = window.image(image, name), window.intrinsics(K)
        self.image_size = size  # the first frame that can be used fixes it
        return Frame(image, points, K, self.T_init.copy(), name)

    def push(self, image: np.ndarray, points: np.ndarray, frame_id: str | None = None) -> MonitorStep:
        """:meth:`update` on one live frame (:meth:`frame`)."""
        return self.update([self.frame(image, points, frame_id)])[0]


def stream(
    cascade: Cascade,
    source: Any,
    T_init: np.ndarray,
    indices: Sequence[int],
    *,
    window: int = 20,
    tolerance_deg: float = 0.5,
    tolerance_m: float = 0.05,
    method: str = "mean",
    warmup: int | None = None,
    batch_size: int = 1,
    min_points: int = MIN_POINTS_IN_VIEW,
    clear_fraction: float = CLEAR_FRACTION,
    data_hint: Path | str | None = None,
    recent: deque[Frame] | None = None,
) -> Iterator[MonitorStep]:
    """An :class:`OnlineMonitor` on the frames ``indices`` of ``source``, in order, ``batch_size`` at a time.

    ``data_hint``: the data folder, named with ``regnet check`` in errors for frames that cannot be read.
    ``recent``: each frame is appended to it before its step is yielded (its maxlen bounds the memory); a frame
    that cannot be read is yielded as :meth:`OnlineMonitor.skip`'s step, appending nothing."""
    if batch_size < 1:
        raise ValueError(f"batch_size (--batch-size) must be >= 1, got {batch_size}")
    online = OnlineMonitor(cascade, T_init, window=window, tolerance_deg=tolerance_deg, tolerance_m=tolerance_m,
                           method=method, warmup=warmup, min_points=min_points, clear_fraction=clear_fraction)
    # a bad frame of a long recording is left out, as one without points is, and the monitoring goes on; when
    # none of the first frames can be read, the recording (or its settings) is what is wrong
    give_up = max(online.warmup, BAD_FRAMES_FIRST)
    read_any = False
    for start in range(0, len(indices), batch_size):
        chunk = indices[start : start + batch_size]
        try:
            loaded: list[Frame | DataError] = list(load_frames(source, chunk))
        except DataError:
            loaded = []
            for i in chunk:
                try:
                    loaded.append(source[i])
                    read_any = True
                except DataError as err:
                    if not read_any and online.position + len(loaded) + 1 >= min(give_up, len(indices)):
                        raise refusal(err, data_hint) from None
                    loaded.append(err)
        read_any = read_any or any(isinstance(f, Frame) for f in loaded)
        # in the chunk's order: each run of readable frames is one batch, a bad frame its own step between them
        run: list[tuple[int, Frame]] = []
        for i, item in [*zip(chunk, loaded, strict=True), (None, None)]:
            if isinstance(item, Frame):
                run.append((i, item))
                continue
            if run:
                frames = [f for _, f in run]
                for frame, step in zip(frames, online.update(frames, [k for k, _ in run]), strict=True):
                    if recent is not None:
                        recent.append(frame)
                    yield step
                run = []
            if item is not None:
                yield online.skip(_frame_name(source, i), str(item), i)


def _frame_name(source: Any, index: int) -> str:
    """A frame's id for a frame that could not be read: its image's stem, else its index (of the recording under
    a :class:`StepDecalibration`)."""
    source = source.source if isinstance(source, StepDecalibration) else source
    images = getattr(source, "image_files", None)
    return f"{getattr(source, 'name', 'frame')}/{Path(images[index]).stem if images else index}"


def _fmt(step: MonitorStep) -> str:
    d = step.decalibration
    # a flag held by the hysteresis: within the tolerance, not yet back within its clear fraction
    state = "EXCEEDS" if step.beyond else "flagged, not yet back" if step.exceeded else \
        "ok" if step.warm else "warming up"
    if step.problem:
        state += f"; could not be read, left out: {step.problem}"
    elif not step.estimate_finite:
        state += "; this frame's estimate is not finite, left out"
    elif not step.used:
        state += f"; only {step.points_in_view} LiDAR points in the image under H_init, left out"
    return (
        f"frame {step.index} {step.frame_id}: φ̄ roll {d[0]:+.3f}° pitch {d[1]:+.3f}° yaw {d[2]:+.3f}° "
        f"x {d[3]:+.4f} y {d[4]:+.4f} z {d[5]:+.4f} m | {step.angle_deg:.3f}° / {step.translation_m:.4f} m "
        f"[{state}]"
    )


def monitor(
    cascade: Cascade,
    source: Any,
    T_init: np.ndarray,
    indices: Sequence[int],
    *,
    window: int = 20,
    tolerance_deg: float = 0.5,
    tolerance_m: float = 0.05,
    method: str = "mean",
    warmup: int | None = None,
    batch_size: int = 1,
    min_points: int = MIN_POINTS_IN_VIEW,
    clear_fraction: float = CLEAR_FRACTION,
    every: int = 1,
    quiet: bool = False,
    csv_path: Path | None = None,
    data_hint: Path | str | None = None,
    check_frames: int = CHECK_FRAMES,
) -> tuple[int, list[MonitorStep], list[str]]:
    """Stream, print the state every ``every`` frames and flag leaving the tolerance; cross-check each flag
    with the edge alignment of the ``check_frames`` frames from it on (0 = off; see the module docstring).

    → (exit status: :data:`EXIT_OK` or :data:`EXIT_FLAGGED`, every step, the log lines: flags, their
    cross-checks, returns within tolerance).
    """
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    if check_frames < 0:
        raise ValueError(f"--check-frames must be >= 0 (0 = off), got {check_frames}")
    recent: deque[Frame] | None = deque(maxlen=check_frames) if check_frames else None
    min_depth = cascade.experts[0].preprocessing.min_depth
    steps: list[MonitorStep] = []
    events: list[str] = []
    flagged = False
    checking: int | None = None  # position of the flag whose cross-check waits for its frames

    def cross_check(first: int, last: MonitorStep) -> None:
        """Log the cross-check of the flag at position ``first`` over the frames up to ``last``."""
        oldest = steps[-1].position - len(recent) + 1  # the position of recent[0]
        frames = list(recent)[first - oldest : last.position - oldest + 1]
        # only the frames the filter used, as regnet calibrate's check: one without points in view scores 0 under
        # both calibrations and would pull the verdict towards inconclusive
        used = [s.used for s in steps[first : last.position + 1]]
        line = _cross_check([f for f, u in zip(frames, used, strict=True) if u], steps[first].index, last, T_init,
                            min_depth, left_out=used.count(False))
        events.append(line)
        sys.stdout.flush()
        print(line, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        for step in stream(
            cascade,
            source,
            T_init,
            indices,
            window=window,
            tolerance_deg=tolerance_deg,
            tolerance_m=tolerance_m,
            method=method,
            warmup=warmup,
            batch_size=batch_size,
            min_points=min_points,
            clear_fraction=clear_fraction,
            data_hint=data_hint,
            recent=recent,
        ):
            if step.problem and recent is not None:
                # the cross-check scores consecutive frames: a pending one runs now, on those since its flag
                if checking is not None:
                    cross_check(checking, steps[-1])
                    checking = None
                recent.clear()
            steps.append(step)
            if not quiet and step.position % every == 0:
                print(_fmt(step), flush=True)
            if checking is not None and step.position - checking + 1 == check_frames:
                cross_check(checking, step)
                checking = None
            if step.exceeded != flagged:
                flagged = step.exceeded
                if flagged:
                    if checking is not None:  # flagged again before the last check had all its frames
                        cross_check(checking, steps[-2])
                    checking = step.position if recent is not None else None
                    # three decimals (metres: four, as each frame's line): at fewer, 0.499° "back within" a 0.5°
                    # tolerance read 0.50°, and 0.0501 m "exceeds" 0.05 m read 0.050
                    line = (
                        f"DECALIBRATION frame {step.index} ({step.frame_id}): {step.angle_deg:.3f}° / "
                        f"{step.translation_m:.4f} m exceeds tolerance {tolerance_deg:g}° / {tolerance_m:g} m"
                    )
                else:
                    line = (
                        f"back within tolerance at frame {step.index} ({step.frame_id}): "
                        f"{step.angle_deg:.3f}° / {step.translation_m:.4f} m (within {clear_fraction:.0%} of it)"
                    )
                events.append(line)
                sys.stdout.flush()
                print(line, file=sys.stderr, flush=True)
                if checking == step.position and check_frames == 1:  # the flagged frame is all it checks
                    cross_check(checking, step)
                    checking = None
        if checking is not None:  # the recording ended first: check with the frames there are
            cross_check(checking, steps[-1])
        # a run that monitored nothing fails here, before --csv is written: it must not replace an earlier log
        broken = sum(not s.estimate_finite for s in steps)
        unreadable = [s for s in steps if s.problem]
        sparse = [s for s in steps if s.estimate_finite and not s.used and not s.problem]
        if steps and broken == len(steps):
            raise ValueError(f"cascade {cascade.name!r}: its estimate was not finite on any of the {len(steps)} "
                             f"frames, so nothing was monitored; do its checkpoints hold NaN weights?")
        few = (f"fewer than {min_points} LiDAR points in the image under the initial calibration (at most "
               f"{max(s.points_in_view for s in sparse)}; --min-points)" if sparse else "")
        if steps and len(sparse) == len(steps):
            raise DataError(f"{getattr(source, 'name', 'the recording')}: all {len(steps)} frames have {few}, so "
                            f"nothing was monitored: {T_CAM_VELO_HINT}")
        if steps and not any(s.warm for s in steps):
            used = sum(s.used for s in steps)
            raise DataError(f"{getattr(source, 'name', 'the recording')}: only {used} of {len(steps)} frames could "
                            f"be used ({broken} with a non-finite estimate, {len(sparse)} with "
                            f"{few or 'enough points'}, {len(unreadable)} unreadable), fewer than the warm-up of "
                            f"{warmup or window}: nothing could ever be flagged"
                            + (f"; the first unreadable: {unreadable[0].problem}" if unreadable else ""))
    except BaseException as stop:
        # the frames seen so far are worth keeping, but never under the name of a complete record
        if csv_path is not None and steps:
            partial = partial_csv_path(csv_path)
            atomic_write_text(partial, _csv(steps))
            why = "error" if isinstance(stop, Exception) else "stop"  # KeyboardInterrupt, SIGTERM's SystemExit
            print(f"wrote the {len(steps)} frames seen before the {why} to {partial}", file=sys.stderr, flush=True)
        raise
    if csv_path is not None and steps:
        atomic_write_text(csv_path, _csv(steps))
        partial_csv_path(csv_path).unlink(missing_ok=True)
    seconds = time.perf_counter() - t0
    if broken:
        print(f"warning: the cascade's estimate was not finite on {broken} of {len(steps)} frames; they were "
              f"left out of the filter", file=sys.stderr, flush=True)
    if sparse:
        print(f"warning: {len(sparse)} of {len(steps)} frames had {few}; they were left out of the filter",
              file=sys.stderr, flush=True)
    if unreadable:
        print(f"warning: {len(unreadable)} of {len(steps)} frames could not be read and were left out of the "
              f"filter (the first: {unreadable[0].problem}); `regnet check {data_hint or 'DATA'}` lists every "
              "problem", file=sys.stderr, flush=True)
    if steps:
        print(
            f"{len(steps)} frames, {1e3 * seconds / len(steps):.1f} ms/frame; "
            f"{sum(e.startswith('DECALIBRATION') for e in events)} decalibration(s) flagged"
        )
        last = steps[-1]
        used = [s for s in steps if s.used][-window:]
        stale = f", the last of them frame {used[-1].index}" if used and used[-1] is not last else ""
        print(f"current T_cam_velo (LiDAR -> camera, metres, filtered over the last {len(used)} frames used{stale}):")
        for row in last.T_filtered:
            print("  " + "  ".join(f"{v: .9f}" for v in row))
    status = EXIT_FLAGGED if any(s.exceeded for s in steps) else EXIT_OK
    return status, steps, events


def partial_csv_path(csv_path: Path) -> Path:
    """Where an interrupted monitor leaves its frames: ``<name>.partial<suffix>`` beside ``--csv``, or beside the
    file a symlinked ``--csv`` names: the folder the up-front check found writable (check_output_path)."""
    csv_path = written_path(csv_path)
    return csv_path.with_name(f"{csv_path.stem}.partial{csv_path.suffix}")


def _cross_check(frames: Sequence[Frame], flag_index: int, last: MonitorStep, T_init: np.ndarray,
                 min_depth: float, left_out: int = 0) -> str:
    """A flag's cross-check line: the edge alignment of ``frames`` (the used ones from the flagged frame
    ``flag_index`` to ``last``; ``left_out`` others, not used, between them) under H_init and under the estimate
    after ``last``."""
    which = f"frame {flag_index}" if flag_index == last.index else f"frames {flag_index}-{last.index}"
    skipped = f"; {left_out} left out, not used by the filter" if left_out else ""
    if not frames:
        return f"  edge alignment of {which} (after the flag{skipped}): not checked, no frame to score"
    a = compare_alignment(frames, {"initial": T_init, "estimate": last.T_filtered}, min_depth)
    note = _VERDICT_NOTE.get(a["verdict"])
    return (f"  edge alignment of {which} (after the flag{skipped}): {alignment_line(a)}: "
            f"{a['verdict']}" + (f"; {note}" if note else ""))


def _csv(steps: Sequence[MonitorStep]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(
        ["position", "index", "frame_id", *AXES, "angle_deg", "translation_m", "warm", "exceeded",
         "beyond", "estimate_finite", "points_in_view", "used", "problem"]
    )
    for s in steps:
        writer.writerow(
            [
                s.position,
                s.index,
                s.frame_id,
                *(f"{v:.6g}" for v in s.decalibration),
                f"{s.angle_deg:.6g}",
                f"{s.translation_m:.6g}",
                int(s.warm),
                int(s.exceeded),  # the flag, held until the estimate is back well inside (hysteresis)
                int(s.beyond),
                int(s.estimate_finite),
                s.points_in_view,
                int(s.used),
                s.problem,
            ]
        )
    return buf.getvalue()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} monitor",
        description="Stream frames in order through the online cascade, filter over a sliding window and "
        "flag "
        "a decalibration beyond the tolerance. Exit status 0: within tolerance throughout; 3: flagged; "
        "2: bad input (see docs/calibrate.md).",
    )
    add_recording_arguments(
        p,
        cascade_example="conf/cascade/online.yaml",
        init_help="initial calibration (formats as for regnet calibrate; default: the data folder's own)",
    )
    p.add_argument("--window", type=int, default=20, help="frames in the sliding window (default 20)")
    p.add_argument(
        "--filter",
        default="mean",
        choices=METHODS,
        help="mean = moving average (default), median = sliding median",
    )
    p.add_argument(
        "--tolerance-deg",
        type=float,
        default=0.5,
        help="flag a rotation (geodesic angle) above this, degrees (default 0.5)",
    )
    p.add_argument(
        "--tolerance-m", type=float, default=0.05, help="flag a translation above this, metres (default 0.05)"
    )
    p.add_argument("--warmup", type=int, help="frames before anything can be flagged (default: --window)")
    p.add_argument(
        "--clear-fraction",
        type=float,
        default=CLEAR_FRACTION,
        metavar="F",
        help=f"a flag clears once the estimate is within F times both tolerances (default {CLEAR_FRACTION:g}; 1 = "
        "no hysteresis: an estimate at the tolerance flags on every crossing)",
    )
    p.add_argument("--every", type=int, default=1, help="print the estimate every K frames (default 1)")
    p.add_argument(
        "--inject-step",
        type=float,
        nargs=7,
        metavar=("FRAME", "ROLL", "PITCH", "YAW", "X", "Y", "Z"),
        help="demo/test: move the LiDAR by φ (degrees, metres) from frame FRAME on",
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=1,
        help="frames per cascade call when replaying a recording (default 1; results are the same)",
    )
    p.add_argument(
        "--check-frames",
        type=int,
        default=CHECK_FRAMES,
        help=f"cross-check each flag with the edge alignment of the N frames from it on (default {CHECK_FRAMES}; "
        f"0 = off)",
    )
    p.add_argument("--csv", type=Path, help="write every frame's state to this CSV file")
    p.add_argument("--quiet", action="store_true", help="print only flags and the summary")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``regnet monitor``; bad input raises ValueError (``regnet`` prints it as one line, exit 2)."""
    args = _parser().parse_args(argv)
    set_threads(args.threads)
    if args.window < 1:
        raise ValueError(f"--window must be >= 1 frame, got {args.window}")
    if args.csv is not None:
        check_output_path(args.csv, "--csv", folder=False)
    cascade = Cascade.from_yaml(args.cascade, device=resolve_device(args.device))
    source = open_recording(args.data, cascade)
    try:
        # a truncated scan, found before the stream starts rather than when it reaches that frame
        check_point_file_sizes(getattr(source, "point_files", ()))
    except DataError as err:
        raise refusal(err, args.data) from None
    if args.csv is not None:
        inputs = [Path(args.cascade), *cascade.input_files(), *([Path(args.init)] if args.init else [])]
        check_not_source(args.csv, "--csv", [source], [p for p in inputs if p.is_file()])
    T_init = read_calibration(args.init, source) if args.init else np.asarray(source.T_cam_velo, np.float64)
    described = f"the calibration to monitor ({args.init or input_calibration_files(source)[-1]})"
    # the mounting (a T in cm) and the attitude (an inverted T_cam_velo, which the stream would flag as a plausible
    # knock of a few degrees, with nothing else to say so), from one call; warned of, not refused
    for problem in calibration_problems(T_init):
        if problem:
            warnings.warn(f"{described}: {problem}", stacklevel=1)
    indices = select_frames(len(source), args.frames_step, args.max_frames)
    warmup = args.window if args.warmup is None else args.warmup
    if len(indices) < warmup:
        raise ValueError(f"{args.data}: {len(indices)} frame(s) selected, fewer than the warm-up of {warmup} "
                         "(--warmup, default --window): nothing could ever be flagged; lower --window or --warmup")
    if args.inject_step is not None:
        frame = args.inject_step[0]
        if not math.isfinite(frame) or frame != int(frame):  # int() of inf is an OverflowError, of NaN a bare one
            raise ValueError(f"--inject-step: FRAME must be a frame index, got {frame}")
        if int(frame) > indices[-1]:
            raise ValueError(f"--inject-step: frame {int(frame)} comes after the last selected frame, "
                             f"{indices[-1]} (--max-frames / --frames-step): the step would never be seen")
        try:
            step = transform_from_params(args.inject_step[1:])
        except ValueError as err:
            raise ValueError(f"--inject-step: {err}") from None
        source = StepDecalibration(source, int(frame), step)
    with terminated_as_exit():  # systemctl stop, docker stop, timeout: the frames seen go to the partial CSV
        status, steps, _ = monitor(
            cascade,
            source,
            T_init,
            indices,
            window=args.window,
            tolerance_deg=args.tolerance_deg,
            tolerance_m=args.tolerance_m,
            method=args.filter,
            warmup=args.warmup,
            batch_size=args.batch_size,
            min_points=args.min_points,
            clear_fraction=args.clear_fraction,
            every=args.every,
            quiet=args.quiet,
            csv_path=args.csv,
            data_hint=args.data,
            check_frames=args.check_frames,
        )
    if args.inject_step is not None and steps:
        err = pose_error(torch.from_numpy(steps[-1].T_filtered), torch.from_numpy(steps[-1].T_true))
        print(
            f"injected step at frame {source.start}; the last estimate is {float(err['angle_deg']):.3f}° / "
            f"{float(err['translation_m']):.4f} m from the true calibration"
        )
    return status
