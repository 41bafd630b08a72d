"""``regnet calibrate``: a rig's ``T_cam_velo`` from a recording and a cascade — no ground truth needed.

Pipeline: open the data folder (KITTI raw drive, KITTI odometry sequence or own-rig folder, cropped to the
cascade's crop) → start from an initial calibration H_init (``--init``; default: the folder's own) → run the
cascade on every selected frame, batched → reject unusable frames → filter the per-frame estimates over the
sequence (:func:`regnet_pl.filtering.filter_estimates`, median by default, the paper's best) → write.

Conventions as in :mod:`regnet_pl.geometry`: ``T_cam_velo`` maps LiDAR points (metres) into the camera; the
estimated decalibration of frame i is ``φ̂_i = inverse(Ĥ_i) · H_init`` (LiDAR frame), so the result is
``Ĥ = H_init · φ̄⁻¹`` with φ̄ the filtered φ̂_i. Angles are in degrees, lengths in metres.

Rejected frames (counted by reason in every output):

* ``too_few_points``: fewer than ``min_points`` LiDAR points project into the (cropped) image under H_init,
  at least the first expert's ``min_depth`` in front of the camera — nothing for the network to match;
* ``not_finite``: the cascade's estimate has NaN/inf entries;
* ``outlier``: φ̂_i lies more than ``outlier_sigma`` robust standard deviations from the median of the
  remaining frames in any of roll, pitch, yaw, x, y, z. The robust σ is 1.4826 · MAD, floored at
  0.05° / 5 mm so that a tight cluster does not reject frames for differences nobody could see. One
  pass, applied only when at least 4 frames are left; ``outlier_sigma = 0`` turns it off.

Outputs: each run writes a new folder ``DIR/run-NNN`` (NNN one more than the highest run there), assembled
under a hidden temporary name and renamed into place when complete — a run folder is whole or absent,
earlier runs are never touched, and nothing is ever written next to the input. ``DIR/latest`` is a symlink
to the newest run. A run folder holds:

* the estimate in the input's own format: ``calib_velo_to_cam.txt`` (KITTI raw), ``calib.txt`` (KITTI
  odometry) or ``calib.yaml`` (own rig), written by the source's ``write_calibration``;
* ``calibration.yaml`` / ``calibration.json``: T_cam_velo, its parameters, the correction of H_init, the
  per-axis spread of the per-frame estimates, frames used/rejected, inputs, the settings, command line and
  provenance (:func:`regnet_pl.tracking.provenance`), and — when the initial
  calibration is not the folder's own — the error before and after against the folder's calibration;
* ``estimates.csv``: every frame's φ̂_i, points in view and status;
* ``overlays/*.png``: the points projected with H_init and with the estimate on a few frames;
* ``report.md``: the same in words.

Alignment check (no ground truth needed): on up to ``check_frames`` used frames, spread over the recording,
the edge-alignment score of :mod:`regnet_pl.alignment` (how well the scan's depth edges meet the image's
edges; higher = better) of H_init, of the estimate and, when there is one, of the folder's calibration.
The verdict compares the estimate with H_init: ``better`` / ``worse`` when the mean score moved by at least
``ALIGNMENT_TOLERANCE`` (5 %, relative) and the same way on more than half of the frames, ``inconclusive``
otherwise, ``no_edges`` when no depth edge falls into the images. ``worse`` comes with a warning: a cascade
trained on other data (another rig, synthetic drives) can move a good calibration away from the truth with
a confident, consistent estimate, and this is the check that sees it. The score is evidence, not ground
truth: below ~1° / 5 cm it moves by less than the tolerance, and on some scenes (the synthetic drives
among them) a small rotation can even raise it.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import io
import json
import math
import os
import re
import shlex
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from tqdm import tqdm

from regnet_pl import plots
from regnet_pl.alignment import frame_scores
from regnet_pl.cascade import Cascade
from regnet_pl.data.distortion import Distortion
from regnet_pl.data.files import atomic_write_text, check_numbers, check_output_path, check_rigid, load_yaml
from regnet_pl.data.frame import DataError, Frame
from regnet_pl.data.kitti import ODOMETRY_CALIB, VELO_TO_CAM, KittiOdometrySequence, KittiRawDrive, read_calib
from regnet_pl.data.rig import (
    MAX_CAMERA_DISTANCE_M,
    RIG_CALIB,
    T_CAM_VELO_HINT,
    OwnRigFolder,
    calibration_problems,
    check_not_source,
    detect_layout,
    input_calibration_files,
    mounting_problem,
    open_source,
)
from regnet_pl.exits import program, terminated_as_exit
from regnet_pl.filtering import METHODS, estimated_decalibrations, filter_estimates
from regnet_pl.geometry import (
    matrix_to_quaternion,
    params_to_se3,
    pose_error,
    rotation_angle,
    se3_inverse,
    se3_to_params,
)
from regnet_pl.projection import MIN_POINTS_IN_VIEW
from regnet_pl.protocol import signed_errors
from regnet_pl.runtime import add_threads_argument, resolve_device, set_threads
from regnet_pl.tracking import provenance, provenance_line

__all__ = [
    "AXES",
    "CalibrationRun",
    "alignment_check",
    "alignment_line",
    "alignment_verdict",
    "calibrate",
    "compare_alignment",
    "estimate",
    "load_frames",
    "main",
    "read_calibration",
    "reject_outliers",
    "select_frames",
    "spread",
    "transform_from_params",
    "write_run",
]

AXES = ("roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")
# 2: reference.error_* and stages[].error hold signed per-axis residuals (they were absolute)
# 3: spread is null for a single used frame (it was 0, which read as certainty)
FORMAT_VERSION = 3
CONVENTION = {
    "T_cam_velo": "LiDAR -> camera: p_camera = T_cam_velo · [p_lidar; 1], metres",
    "camera_frame": "the camera's optical frame (OpenCV / ROS optical: x right, y down, z forward), of the "
    "undistorted image whose K the data states",
    "lidar_frame": "the LiDAR's own frame, that of its points",
    "T_cam_velo_params": "roll, pitch, yaw in degrees of R = Rz·Ry·Rx, and the translation in metres",
    "camera_in_lidar": "the same for inverse(T_cam_velo): the camera's pose in the LiDAR frame",
    "ros_tf": "the transform of child_frame (LiDAR) in parent_frame (camera optical), as tf2 takes it",
}
MAD_TO_SIGMA = 1.4826  # σ of a normal distribution per median absolute deviation
SIGMA_FLOOR = np.array([0.05, 0.05, 0.05, 0.005, 0.005, 0.005])  # degrees, metres
MIN_FRAMES_FOR_OUTLIERS = 4
RUN_PATTERN = re.compile(r"^run-(\d+)$")
CHECK_FRAMES = 20
EXIT_WARNED = 3  # with --strict: the alignment check warned (as regnet monitor's 3: look before you trust it)
# Relative change of the mean edge-alignment score below which the verdict is "inconclusive". On the real KITTI
# sample 0.26° of yaw moves it by 3 %, 7 cm of height by 5 %, 30 cm along the viewing axis by 7 %, 72 cm by
# 18 %; on a synthetic drive 0.8° of roll *raises* it by 2.5 %: a smaller tolerance would give verdicts that
# the score cannot back.
ALIGNMENT_TOLERANCE = 0.05


# ------------------------------------------------------------------------------------ calibration files


def _matrix(values: Any, where: str) -> np.ndarray:
    try:
        T = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise DataError(f"{where}: expected a 4x4 (or 3x4) matrix of numbers ({err})") from None
    if T.size == 12:
        T = np.vstack([T.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
    elif T.size == 16:
        T = T.reshape(4, 4)
    else:
        raise DataError(f"{where}: expected a 4x4 (or 3x4) matrix, got {T.size} values")
    return check_rigid(T, where)


def read_calibration(path: Path | str, source: Any) -> np.ndarray:
    """``T_cam_velo`` (4×4, LiDAR → this source's camera, metres) from a calibration file.

    Formats: a KITTI raw ``calib_velo_to_cam.txt`` (``R``, ``T``; needs a KITTI raw ``source`` for its
    rectification), a KITTI odometry ``calib.txt`` (``Tr``; needs an odometry ``source``), an own-rig
    ``calib.yaml`` or this command's ``calibration.yaml``/``.json`` (key ``T_cam_velo``), a bare 4×4 or 3×4
    matrix in ``.yaml``/``.json``/``.txt`` (whitespace-separated numbers) or ``.npy``.
    """
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise DataError(f"{where}: calibration file not found")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            values = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DataError(f"{where}: unreadable .npy file ({err})") from None
        return _matrix(values, where)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{where}: unreadable calibration file ({err})") from None
    if suffix in (".yaml", ".yml", ".json"):
        data = load_yaml(path)  # YAML is a superset of JSON
        if isinstance(data, Mapping):
            if "T_cam_velo" not in data:
                raise DataError(f"{where}: expected a key 'T_cam_velo' (a 4x4 matrix, LiDAR -> camera)")
            _warn_other_camera(data, where, source)
            data = data["T_cam_velo"]
        check_numbers(data, f"{where}: T_cam_velo")
        return _matrix(data, f"{where}: T_cam_velo")
    if ":" not in text:
        if not text.strip():
            raise DataError(f"{where}: empty file; expected 16 (or 12) numbers of a 4x4 matrix")
        try:
            values = np.loadtxt(io.StringIO(text), dtype=np.float64)
        except ValueError as err:
            raise DataError(f"{where}: expected 16 (or 12) numbers of a 4x4 matrix ({err})") from None
        return _matrix(values, where)
    keys = read_calib(path, {})  # refuses a key given twice, as the data folder's own calibration does
    if "R" in keys and "T" in keys:
        read_calib(path, {"R": 9, "T": 3})  # the sizes, with the file and the key named
        if not isinstance(source, KittiRawDrive):
            raise DataError(
                f"{where}: a KITTI raw {VELO_TO_CAM} (R, T) needs a KITTI raw drive as --data "
                f"(its rectification turns it into T_cam_velo)"
            )
        velo_to_cam = _matrix(np.hstack([keys["R"].reshape(3, 3), keys["T"].reshape(3, 1)]), f"{where}: R, T")
        # the drive's own T_cam_velo = rect · velo_to_cam, so rect = T_cam_velo · inverse(velo_to_cam)
        return source.T_cam_velo @ np.linalg.inv(source.T_velo_to_cam) @ velo_to_cam
    if "Tr" in keys:
        if not isinstance(source, KittiOdometrySequence):
            raise DataError(
                f"{where}: a KITTI odometry {ODOMETRY_CALIB} (Tr) needs a KITTI odometry sequence as --data"
            )
        return source.T_cam_velo @ np.linalg.inv(source.Tr) @ _matrix(keys["Tr"], f"{where}: Tr")
    raise DataError(
        f"{where}: a KITTI calibration file needs R and T (calib_velo_to_cam.txt) or Tr "
        f"(odometry calib.txt); found keys {sorted(keys)}"
    )


def _lens(distortion: Distortion | None) -> tuple[str, np.ndarray] | None:
    """A distortion as (family, coefficients), None for none or all-zero coefficients (the same pinhole).
    plumb_bob is rational_polynomial with k4-k6 zero (and k3 zero when 4 are given): one family, padded to 8."""
    if distortion is None or not np.any(distortion.coefficients):
        return None
    if distortion.model == "equidistant":
        return "equidistant", np.asarray(distortion.coefficients)
    coefficients = np.asarray(distortion.coefficients)
    return "plumb_bob / rational_polynomial", np.pad(coefficients, (0, 8 - len(coefficients)))


def _warn_other_camera(data: Mapping, where: str, source: Any) -> None:
    """Warn when a calibration file for T_cam_velo also states a K, image size or (with a K) lens distortion other
    than the data's: only its T_cam_velo is read, and an extrinsic calibration of another camera (or resolution,
    or one calibrated again with its lens) is no start for this one."""
    try:
        K = np.asarray(data.get("K", source.calib_K), np.float64)
        size = tuple(data.get("image_size", source.calib_image_size))
        other = K.shape != (3, 3) or not np.allclose(K, source.calib_K, rtol=1e-6, atol=1e-6)
    except (TypeError, ValueError):
        other = True
    if other or size != tuple(source.calib_image_size):
        warnings.warn(f"{where}: its K / image_size differ from those of the data ({source.name}); only its "
                      "T_cam_velo is used, with the data's K. Is it the calibration of another camera?", stacklevel=3)
        return
    if "K" not in data:  # this command's calibration.yaml states no camera, and so no lens either
        return
    try:
        file_lens = (Distortion.parse(data.get("distortion_model", "plumb_bob"), data["distortion"], where)
                     if "distortion" in data else None)
        have = _lens(file_lens)
    except DataError:
        file_lens, have = None, ("unreadable", np.zeros(0))
    data_lens = getattr(source, "distortion", None)
    want = _lens(data_lens)
    same = (have is None and want is None) or (
        have is not None and want is not None and have[0] == want[0] and have[1].shape == want[1].shape
        and np.allclose(have[1], want[1], rtol=1e-6, atol=1e-9))
    if not same:
        def say(lens: Distortion | None, compared: tuple[str, np.ndarray] | None) -> str:
            # as its file writes it, not as compared (plumb_bob padded to rational_polynomial's 8)
            if compared is None or lens is None:
                return "none" if compared is None else compared[0]
            return f"{lens.model} {list(lens.coefficients)}"
        used = "the data's undistortion" if want is not None else "the data's images as they are (no distortion)"
        warnings.warn(f"{where}: its lens distortion ({say(file_lens, have)}) differs from the data's "
                      f"({say(data_lens, want)}, "
                      f"{source.name}); only its T_cam_velo is used, with {used}. Is it the calibration of another "
                      "camera, or one before the lens was calibrated?", stacklevel=3)


def native_calibration_name(source: Any) -> str:
    """File name of the source's own calibration format (what ``source.write_calibration`` writes)."""
    if isinstance(source, KittiRawDrive):
        return VELO_TO_CAM
    if isinstance(source, KittiOdometrySequence):
        return ODOMETRY_CALIB
    if isinstance(source, OwnRigFolder):
        return RIG_CALIB
    raise TypeError(f"no native calibration format for {type(source).__name__}")


# --------------------------------------------------------------------------------------- estimation


def _params(T: torch.Tensor) -> np.ndarray:
    """``...×4×4`` → ``...×6`` (roll, pitch, yaw in degrees, x, y, z in metres)."""
    p = se3_to_params(T.double()).numpy().copy()
    p[..., :3] = np.degrees(p[..., :3])
    return p


def reject_outliers(params: np.ndarray, sigma: float) -> np.ndarray:
    """Boolean mask of the rows of F×6 ``params`` (deg, m) more than ``sigma`` robust σ from the median.

    See the module docstring; all False when ``sigma`` is 0 or fewer than 4 rows are given.
    """
    if sigma <= 0 or len(params) < MIN_FRAMES_FOR_OUTLIERS:
        return np.zeros(len(params), dtype=bool)
    median = np.median(params, axis=0)
    robust = np.maximum(MAD_TO_SIGMA * np.median(np.abs(params - median), axis=0), SIGMA_FLOOR)
    return (np.abs(params - median) > sigma * robust).any(axis=1)


def spread(params: np.ndarray, method: str) -> dict[str, dict[str, float | None]]:
    """Per-axis spread of per-frame estimates (F×6, deg / m): std, MAD-based σ, IQR and standard error.

    The standard error of the filtered value assumes independent frames (consecutive frames are not), so
    it is a lower bound; for the median it is 1.2533 · σ_MAD / √F, for the mean std / √F. All None for one
    frame: its spread is unknown, not zero.
    """
    n = len(params)
    if n < 2:
        return {axis: dict.fromkeys(("std", "sigma_mad", "iqr", "standard_error")) for axis in AXES}
    std = params.std(axis=0, ddof=1)
    sigma = MAD_TO_SIGMA * np.median(np.abs(params - np.median(params, axis=0)), axis=0)
    q25, q75 = np.percentile(params, [25, 75], axis=0)
    stderr = (1.2533 * sigma if method == "median" else std) / math.sqrt(n)
    return {
        axis: {
            "std": float(std[i]),
            "sigma_mad": float(sigma[i]),
            "iqr": float(q75[i] - q25[i]),
            "standard_error": float(stderr[i]),
        }
        for i, axis in enumerate(AXES)
    }


@dataclass
class CalibrationRun:
    """What :func:`estimate` computed (float64; transforms are T_cam_velo, LiDAR → camera, metres).

    T_stages: F×(S+1)×4×4 per-frame estimates after each stage (stage 0 = T_init).
    filtered: (S+1)×4×4 the filtered estimate after each stage over the used frames; ``T_final`` = the last.
    status: F strings, ``"used"`` or the reason the frame was rejected (see the module docstring).
    overlay_frames: the frames kept for the overlay images, by position in ``frame_ids``.
    """

    T_init: np.ndarray
    T_final: np.ndarray
    T_stages: np.ndarray
    filtered: np.ndarray
    frame_ids: list[str]
    indices: list[int]
    points_in_view: np.ndarray
    status: list[str]
    method: str
    stage_names: list[str]
    seconds: float
    overlay_frames: dict[int, Frame]

    @property
    def used(self) -> np.ndarray:
        return np.array([s == "used" for s in self.status], dtype=bool)

    def rejected(self) -> dict[str, int]:
        """Reason → number of frames rejected for it."""
        counts: dict[str, int] = {}
        for s in self.status:
            if s != "used":
                counts[s] = counts.get(s, 0) + 1
        return counts

    def frame_params(self) -> np.ndarray:
        """F×6 (deg, m) estimated decalibrations φ̂_i of H_init after the last stage."""
        return _params(
            estimated_decalibrations(torch.from_numpy(self.T_stages[:, -1]), torch.from_numpy(self.T_init))
        )


def outlier_rejection(run: CalibrationRun, sigma: float) -> str:
    """Whether :func:`reject_outliers` ran on ``run`` at ``sigma``: a count of 0 outliers means "none exceeded" only
    when it did."""
    if sigma <= 0:
        return "off (outlier_sigma 0)"
    checked = sum(s in ("used", "outlier") for s in run.status)
    if checked < MIN_FRAMES_FOR_OUTLIERS:
        return f"not applied ({checked} frames left for it, fewer than {MIN_FRAMES_FOR_OUTLIERS})"
    return f"applied at {sigma:g} robust σ"


def transform_from_params(values: Sequence[float]) -> np.ndarray:
    """4×4 from (roll, pitch, yaw in degrees, x, y, z in metres), R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    if len(values) != 6:
        raise ValueError(f"a transform needs 6 values (roll, pitch, yaw °, x, y, z m), got {len(values)}")
    if not np.isfinite(np.asarray(values, dtype=np.float64)).all():
        raise ValueError(f"a transform needs finite values (roll, pitch, yaw °, x, y, z m), got {list(values)}")
    if np.abs(np.asarray(values[:3], dtype=np.float64)).max() > 180:
        # 400° is a valid 40° rotation, but nobody means it so: a unit or a typo, not a decalibration
        raise ValueError(f"a transform's roll, pitch and yaw are degrees in [-180, 180], got {list(values[:3])}")
    p = torch.tensor([*np.radians(values[:3]), *values[3:]], dtype=torch.float64)
    return params_to_se3(p).numpy()


def select_frames(n: int, step: int = 1, max_frames: int | None = None) -> list[int]:
    """Indices ``0, step, 2·step, …`` of ``n`` frames, at most ``max_frames`` of them."""
    if step < 1:
        raise ValueError(f"--frames-step must be >= 1, got {step}")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1, got {max_frames}")
    return list(range(0, n, step))[:max_frames]


def refusal(err: DataError, data: Path | str | None) -> DataError:
    """``err`` (from opening or loading ``data``) with the hint that ``regnet check`` lists every problem."""
    if data is None:
        return err
    return DataError(f"{err} (refusing {data}; `regnet check {data}` lists every problem)")


def warn_if_misplaced(T_cam_velo: np.ndarray, description: str) -> None:
    """Warn (not refuse: a rig may be built so) when the calibration to start from puts the camera further from
    the LiDAR than any vehicle's: a result from it would be far off, with no other sign."""
    if problem := mounting_problem(T_cam_velo):
        warnings.warn(f"{description}: {problem}", stacklevel=2)


def open_recording(data: Path, cascade: Cascade) -> Any:
    """The source at ``data`` cropped to the cascade's crop; a DataError (with :func:`refusal`'s hint) if not,
    saying what to do when the rig's images are smaller than the crop the experts were trained on."""
    try:
        return open_source(data, crop=cascade.crop)
    except DataError as err:
        if cascade.crop is None:  # the same open again would fail the same way
            raise refusal(err, data) from None
        try:
            H, W = open_source(data).calib_image_size
        except DataError:
            raise refusal(err, data) from None
        h, w = cascade.crop
        if h > H or w > W:
            raise DataError(f"{data}: its {H}x{W} images do not hold the {h}x{w} crop the cascade's experts "
                            "were trained on (height x width); train or fine-tune experts on this rig at its own "
                            "size (docs/own_rig.md)") from None
        raise refusal(err, data) from None


def load_frames(source: Any, indices: Sequence[int], data: Path | str | None = None) -> list[Frame]:
    """``source[i]`` for each index; a bad frame is a DataError naming the file (and ``regnet check``)."""
    try:
        return [source[i] for i in indices]
    except DataError as err:
        raise refusal(err, data) from None


def estimate(
    cascade: Cascade,
    source: Any,
    T_init: np.ndarray,
    indices: Sequence[int],
    *,
    batch_size: int = 8,
    method: str = "median",
    min_points: int = MIN_POINTS_IN_VIEW,
    outlier_sigma: float = 3.5,
    overlays: int = 3,
    progress: bool = True,
    data_hint: Path | str | None = None,
) -> CalibrationRun:
    """Run the cascade from ``T_init`` on the frames ``indices`` of ``source`` (cropped to the cascade's
    crop), reject unusable frames and filter the rest. A DataError if no frame is usable.

    ``data_hint``: the data folder, named with ``regnet check`` in errors for frames that cannot be read."""
    if method not in METHODS:
        raise ValueError(f"--filter must be one of {METHODS}, got {method!r}")
    if batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {batch_size}")
    if min_points < 0:
        raise ValueError(f"--min-points must be >= 0, got {min_points}")
    if not (math.isfinite(outlier_sigma) and outlier_sigma >= 0):
        raise ValueError(f"--outlier-sigma must be a number >= 0 (0 = off), got {outlier_sigma}")
    if overlays < 0:
        raise ValueError(f"--overlays must be >= 0, got {overlays}")
    if not indices:
        raise DataError(f"{source.name}: no frames selected")
    T_init = check_rigid(T_init, "initial calibration")
    T0 = torch.from_numpy(T_init)
    picks = (
        set(np.linspace(0, len(indices) - 1, overlays).round().astype(int).tolist())
        if overlays > 0
        else set()
    )
    T_stages = np.empty((len(indices), len(cascade) + 1, 4, 4))
    in_view = np.empty(len(indices), dtype=np.int64)
    frame_ids: list[str] = []
    kept: dict[int, Frame] = {}
    t0 = time.perf_counter()
    with tqdm(total=len(indices), desc=f"{program()} calibrate", unit="frame", disable=not progress) as bar:
        for start in range(0, len(indices), batch_size):
            chunk = range(start, min(start + batch_size, len(indices)))
            frames = load_frames(source, [indices[j] for j in chunk], data_hint)
            result = cascade.run_frames(frames, T0, warn=False)  # too few points: the frame is rejected, and said
            T_stages[chunk.start : chunk.stop] = result.T.transpose(0, 1).numpy()
            in_view[chunk.start : chunk.stop] = result.points_in_view
            for j, frame in zip(chunk, frames, strict=True):
                frame_ids.append(frame.frame_id)
                if j in picks:
                    kept[j] = frame
            bar.update(len(frames))
    seconds = time.perf_counter() - t0

    status = ["used"] * len(indices)
    for j in range(len(indices)):
        if in_view[j] < min_points:
            status[j] = "too_few_points"
        elif not np.isfinite(T_stages[j]).all():
            status[j] = "not_finite"
    candidates = [j for j, s in enumerate(status) if s == "used"]
    if candidates:
        phi = _params(estimated_decalibrations(torch.from_numpy(T_stages[candidates, -1]), T0))
        for j, out in zip(candidates, reject_outliers(phi, outlier_sigma), strict=True):
            if out:
                status[j] = "outlier"
    used = [j for j, s in enumerate(status) if s == "used"]
    if not used:
        counts = {s: status.count(s) for s in sorted(set(status))}
        hint = f": {T_CAM_VELO_HINT}" if set(counts) == {"too_few_points"} else ""
        raise DataError(
            f"{source.name}: no usable frame among {len(indices)} "
            f"({', '.join(f'{n} {s}' for s, n in counts.items())}; --min-points is {min_points}){hint}"
        )
    # stage by stage: (S+1)×F×4×4 estimates of the used frames → (S+1)×4×4
    per_stage = torch.from_numpy(T_stages[used]).transpose(0, 1)
    filtered = filter_estimates(per_stage, T0.expand(per_stage.shape[0], 4, 4), method).numpy()
    return CalibrationRun(
        T_init,
        filtered[-1],
        T_stages,
        filtered,
        frame_ids,
        [int(i) for i in indices],
        in_view,
        status,
        method,
        [e.name for e in cascade.experts],
        seconds,
        kept,
    )


def alignment_verdict(
    initial: np.ndarray, estimate: np.ndarray, tolerance: float = ALIGNMENT_TOLERANCE
) -> tuple[str, float | None]:
    """(verdict, relative change of the mean score) of the estimate's per-frame edge-alignment scores against
    H_init's (see the module docstring); the change is None when H_init scores 0."""
    initial, estimate = np.asarray(initial, np.float64), np.asarray(estimate, np.float64)
    before, after = float(initial.mean()), float(estimate.mean())
    if before <= 0:  # H_init puts no depth edge into any image: the estimate must, on most frames
        if after <= 0:
            return "no_edges", None
        return ("better" if np.sum(estimate > 0) > len(estimate) / 2 else "inconclusive"), None
    change = (after - before) / before
    same_way = estimate > initial if change > 0 else estimate < initial
    if abs(change) < tolerance or np.sum(same_way) <= len(initial) / 2:
        return "inconclusive", change
    return ("better" if change > 0 else "worse"), change


def compare_alignment(
    frames: Sequence[Frame], calibrations: Mapping[str, np.ndarray], min_depth: float
) -> dict[str, Any]:
    """Edge-alignment scores of ``frames`` under named calibrations (4×4 T_cam_velo; the first two are
    ``initial`` and ``estimate``), their means, and the verdict of the estimate against the initial one."""
    names = list(calibrations)
    if names[:2] != ["initial", "estimate"]:
        raise ValueError(f"calibrations: expected 'initial' and 'estimate' first, got {names}")
    scores = frame_scores(frames, list(calibrations.values()), min_depth)
    initial, estimate = scores[:, 0], scores[:, 1]
    verdict, change = alignment_verdict(initial, estimate)
    return {
        "what": "edge-alignment score (regnet_pl.alignment: how well the scan's depth edges meet the image's "
        "edges, in [0, 1], higher = better), mean over the frames",
        "frames": len(frames),
        **{name: float(scores[:, c].mean()) for c, name in enumerate(names)},
        "change": change,
        "estimate_higher_on": int(np.sum(estimate > initial)),
        "verdict": verdict,
        "per_frame": [
            {"frame_id": f.frame_id, **{name: float(scores[i, c]) for c, name in enumerate(names)}}
            for i, f in enumerate(frames)
        ],
    }


def alignment_line(a: Mapping[str, Any]) -> str:
    """One line of a :func:`compare_alignment` result, e.g. ``initial 0.283 -> estimate 0.215 (-23.9 %,
    higher on 0 of 8 frames)``."""
    change = "" if a["change"] is None else f"{100 * a['change']:+.1f} %, "
    return (f"initial {a['initial']:.3f} -> estimate {a['estimate']:.3f} ({change}higher on "
            f"{a['estimate_higher_on']} of {a['frames']} frames)")


def alignment_check(
    run: CalibrationRun,
    source: Any,
    T_reference: np.ndarray | None,
    min_depth: float,
    check_frames: int = CHECK_FRAMES,
    data_hint: Path | str | None = None,
) -> dict[str, Any] | None:
    """:func:`compare_alignment` of H_init, the estimate (and T_reference) on up to ``check_frames`` used
    frames, evenly spread, with a warning when the verdict is ``worse``; None when ``check_frames`` is 0."""
    if check_frames < 0:
        raise ValueError(f"--check-frames must be >= 0 (0 = off), got {check_frames}")
    if check_frames == 0:
        return None
    used = np.flatnonzero(run.used)
    # n <= len(used) points at least 1 apart: distinct after rounding
    picks = used[np.linspace(0, len(used) - 1, min(check_frames, len(used))).round().astype(int)]
    frames = load_frames(source, [run.indices[j] for j in picks], data_hint)
    calibrations = {"initial": run.T_init, "estimate": run.T_final}
    if T_reference is not None:
        calibrations["reference"] = T_reference
    result = compare_alignment(frames, calibrations, min_depth)
    result["warning"] = None
    if result["verdict"] == "worse":
        result["warning"] = (
            f"the estimate aligns the LiDAR's depth edges with the image's edges worse than the initial "
            f"calibration, {alignment_line(result)}; look at the overlays before using it. A cascade "
            f"trained on other data (another rig, synthetic drives) can move a good calibration away from "
            f"the truth"
        )
    return result


# ------------------------------------------------------------------------------------------- outputs


def _pose(T: np.ndarray) -> dict[str, float]:
    return {k: float(v) for k, v in zip(AXES, _params(torch.from_numpy(T)), strict=True)}


def input_warnings(correction: np.ndarray, cascade: Cascade, source: Any,
                   T_init: np.ndarray | None = None) -> list[str]:
    """What makes an estimate doubtful whatever the alignment check says: an initial calibration ``T_init``
    (LiDAR → camera, metres; decalibration injected) that puts the camera further from the LiDAR than any vehicle
    does or points it at the sky, the ground or sideways (:func:`~regnet_pl.data.rig.attitude_problem`), a
    correction beyond the range the cascade is made for (its first expert's, per axis), or a crop that
    shows the experts little of the image."""
    warned = []
    # regnet check, monitor and training warn of them too; the cascade, made for a start within its range, gives an
    # estimate from a T given camera → LiDAR all the same
    if T_init is not None:
        warned += [f"the initial calibration: {problem}" for problem in calibration_problems(T_init) if problem]
    first = cascade.experts[0]
    params = _params(torch.from_numpy(correction))
    if first.max_rotation_deg is not None and first.max_translation_m is not None and (
            np.abs(params[:3]).max() > first.max_rotation_deg or np.abs(params[3:]).max() > first.max_translation_m):
        warned.append(
            f"the correction ({_fmt_pose(dict(zip(AXES, params, strict=True)))}) lies beyond the range the cascade "
            f"is made for (its first expert: ±{first.max_rotation_deg:g}° / ±{first.max_translation_m:g} m per "
            "axis): either the initial calibration is more than a decalibration off (is it T_cam_velo, LiDAR → "
            "camera and not its inverse, in metres, into the camera's optical frame?) or the cascade does not "
            "know this rig; look at the overlays")
    crop, full = getattr(source, "crop", None), getattr(source, "calib_image_size", None)
    if crop is not None and full is not None and crop.height * crop.width < 0.5 * full[0] * full[1]:
        warned.append(
            f"the cascade's experts take a {crop.height}x{crop.width} crop (bottom-centred) of the "
            f"{full[0]}x{full[1]} images, {crop.height * crop.width / (full[0] * full[1]):.0%} of each: not the "
            "view they were trained on; train or fine-tune experts at this rig's size (docs/own_rig.md)")
    return warned


def _magnitude(phi: np.ndarray) -> dict[str, float]:
    """Geodesic angle (deg) and translation norm (m) of a 4×4 transform."""
    t = torch.from_numpy(phi)
    return {
        "angle_deg": float(torch.rad2deg(rotation_angle(t[:3, :3]))),
        "translation_m": float(t[:3, 3].norm()),
    }


def _error(T: np.ndarray, T_ref: np.ndarray) -> dict[str, float]:
    """T's error against T_ref: per axis the signed residual ``inverse(T_ref) · T`` (LiDAR frame; roll, pitch,
    yaw in degrees, x, y, z in metres, the convention of ``correction``), its geodesic angle (°) and its
    translation norm (m)."""
    T_t, ref = torch.from_numpy(T), torch.from_numpy(T_ref)
    error = {k: float(v) for k, v in pose_error(T_t, ref).items()}
    # pose_error's per-axis values are absolute; a residual to correct by hand needs its direction
    error.update(zip(AXES, map(float, signed_errors(T_t[None], ref[None])[0]), strict=True))
    return error


def _matrix_list(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in T]


ROS_FRAMES = ("CAMERA_OPTICAL_FRAME", "LIDAR_FRAME")  # placeholders: the rig's names come from --ros-frames


def check_ros_frames(frames: Sequence[str]) -> tuple[str, str]:
    """(camera optical frame, LiDAR frame) names, refused unless two tf frame names."""
    if len(frames) != 2:
        raise ValueError(f"--ros-frames: expected the camera's optical frame and the LiDAR's frame, got {frames!r}")
    for name in frames:
        if not re.fullmatch(r"[A-Za-z_/][A-Za-z0-9_/]*", name):
            raise ValueError(f"--ros-frames: {name!r} is not a ROS frame name (letters, digits, _ and /)")
        if name.startswith("/"):
            # tf1's names; tf2 refuses them in every lookup, so the published estimate would never be found
            raise ValueError(f"--ros-frames: {name!r} starts with '/', which tf2 frame ids cannot (give "
                             f"{name.lstrip('/')})")
    if frames[0] == frames[1]:
        # tf2 ignores a transform whose frame_id and child_frame_id are the same (TF_SELF_TRANSFORM)
        raise ValueError(f"--ros-frames: the camera's optical frame and the LiDAR's frame must differ, got "
                         f"{frames[0]!r} twice")
    return frames[0], frames[1]


def ros_transform(T_cam_velo: np.ndarray, frames: Sequence[str] = ROS_FRAMES) -> dict[str, Any]:
    """``T_cam_velo`` as a ROS tf: the LiDAR frame's pose in the camera's optical frame (parent: camera, child:
    LiDAR), translation in metres and unit quaternion in ROS's x, y, z, w order (w >= 0), with the
    ``static_transform_publisher`` commands of ROS 2 and ROS 1; ``frames``: (camera optical frame, LiDAR
    frame) names."""
    parent, child = check_ros_frames(frames)
    t = [float(v) for v in T_cam_velo[:3, 3]]
    w, x, y, z = (float(v) for v in matrix_to_quaternion(torch.from_numpy(np.asarray(T_cam_velo[:3, :3]))))
    q = [x, y, z, w]
    ros2 = " ".join(f"--{k} {v!r}" for k, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), t + q, strict=True))
    return {
        "parent_frame": parent,  # the camera's optical frame (x right, y down, z forward)
        "child_frame": child,  # the LiDAR's
        "translation_m": t,
        "quaternion_xyzw": q,
        "ros2": f"ros2 run tf2_ros static_transform_publisher {ros2} --frame-id {parent} --child-frame-id {child}",
        "ros1": f"rosrun tf2_ros static_transform_publisher {' '.join(map(repr, t + q))} {parent} {child}",
    }


def summarize(
    run: CalibrationRun,
    *,
    cascade: Cascade,
    cascade_file: str | None,
    data: Path,
    kind: str,
    source: Any,
    T_reference: np.ndarray | None,
    init_description: str,
    settings: Mapping[str, Any],
    command: str | None = None,
    alignment: dict[str, Any] | None = None,
    ros_frames: Sequence[str] = ROS_FRAMES,
) -> dict[str, Any]:
    """The contents of calibration.yaml / .json (plain values); ``settings``: the options that change the estimate
    (frames_step, max_frames, min_points, outlier_sigma, batch_size, …); ``command``: the command line, None
    when called from Python; ``alignment``: :func:`alignment_check`; ``ros_frames``: (camera optical frame,
    LiDAR frame) names of the ``ros_tf`` record."""
    used = run.used
    correction = se3_inverse(torch.from_numpy(run.T_final)) @ torch.from_numpy(run.T_init)
    result: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "provenance": provenance(),
        "command": {"line": command, "cwd": os.getcwd()},
        "settings": dict(settings),
        # the .json has no comments: what the .yaml's first line says, and the frames, said as data
        "convention": {**CONVENTION, "this_camera": source.camera_frame},
        "T_cam_velo": _matrix_list(run.T_final),
        "T_cam_velo_params": _pose(run.T_final),
        "camera_in_lidar": _pose(np.linalg.inv(run.T_final)),
        "ros_tf": ros_transform(run.T_final, ros_frames),
        "T_init": _matrix_list(run.T_init),
        "initial_calibration": init_description,
        "correction": {**_pose(correction.numpy()), **_magnitude(correction.numpy())},
        "spread": spread(run.frame_params()[used], run.method),
        "filter": run.method,
        "frames": {
            "total": len(source),
            "selected": len(run.status),
            "used": int(used.sum()),
            "rejected": int((~used).sum()),
            "rejected_by_reason": run.rejected(),
            "outlier_rejection": outlier_rejection(run, settings["outlier_sigma"]),
        },
        "stages": [
            {
                "index": k,
                "name": "initial" if k == 0 else run.stage_names[k - 1],
                "correction": _magnitude(
                    (se3_inverse(torch.from_numpy(T)) @ torch.from_numpy(run.T_init)).numpy()
                ),
            }
            for k, T in enumerate(run.filtered)
        ],
        "cascade": {**cascade.describe(), "file": cascade_file},
        "data": {
            "path": str(data),
            "kind": kind,
            "name": source.name,
            "crop": list(cascade.crop) if cascade.crop else None,
            "calibration_files": [str(p) for p in input_calibration_files(source)],
        },
        "time": {
            "seconds": run.seconds,
            "ms_per_frame": 1e3 * run.seconds / len(run.status),
            "device": str(cascade.device),
        },
    }
    if T_reference is not None:
        result["reference"] = {
            "what": "the data folder's own calibration (the initial calibration differs from it)",
            "error_before": _error(run.T_init, T_reference),
            "error_after": _error(run.T_final, T_reference),
        }
        for stage, T in zip(result["stages"], run.filtered, strict=True):
            stage["error"] = _error(T, T_reference)
    if alignment is not None:
        result["alignment"] = alignment
    result["warnings"] = input_warnings(correction.numpy(), cascade, source, run.T_init)
    return result


def _estimates_csv(run: CalibrationRun, T_reference: np.ndarray | None) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    extra = ["error_angle_deg", "error_translation_m"] if T_reference is not None else []
    writer.writerow(
        ["frame_id", "index", "status", "points_in_view", *AXES, "angle_deg", "translation_m", *extra]
    )
    params = run.frame_params()
    for j, fid in enumerate(run.frame_ids):
        phi = np.linalg.inv(run.T_stages[j, -1]) @ run.T_init
        row = [
            fid,
            run.indices[j],
            run.status[j],
            int(run.points_in_view[j]),
            *(f"{v:.6g}" for v in params[j]),
            *(f"{v:.6g}" for v in _magnitude(phi).values()),
        ]
        if T_reference is not None:
            err = _error(run.T_stages[j, -1], T_reference)
            row += [f"{err['angle_deg']:.6g}", f"{err['translation_m']:.6g}"]
        writer.writerow(row)
    return buf.getvalue()


def _fmt_pose(p: Mapping[str, float]) -> str:
    return (
        f"roll {p['roll_deg']:+.3f}°, pitch {p['pitch_deg']:+.3f}°, yaw {p['yaw_deg']:+.3f}°, "
        f"x {p['x_m']:+.4f} m, y {p['y_m']:+.4f} m, z {p['z_m']:+.4f} m"
    )


_ALIGNMENT_ROWS = {"initial": "initial calibration", "estimate": "estimate",
                   "reference": "data folder's calibration"}


def _alignment_md(a: Mapping[str, Any]) -> list[str]:
    lines = [
        "## Alignment check (no ground truth)",
        "",
        f"Edge-alignment score (how well the scan's depth edges meet the image's edges; higher = better), mean "
        f"over {a['frames']} frames:",
        "",
        "| calibration | score |",
        "| --- | --- |",
        *(f"| {label} | {a[key]:.4f} |" for key, label in _ALIGNMENT_ROWS.items() if key in a),
        "",
        f"Verdict: **{a['verdict']}**: {alignment_line(a)}.",
    ]
    if a["warning"]:
        lines += ["", f"> **Warning:** {a['warning']}."]
    return lines


def _report_md(summary: Mapping[str, Any], files: Sequence[str], native: str) -> str:
    fr, corr = summary["frames"], summary["correction"]
    lines = [
        f"# Calibration of {summary['data']['name']}",
        "",
        f"* data: `{summary['data']['path']}` ({summary['data']['kind']}), cascade: "
        f"`{summary['cascade']['file']}` ({len(summary['cascade']['experts'])} experts, "
        f"{summary['time']['device']})",
        f"* initial calibration: {summary['initial_calibration']}",
        f"* frames: {fr['selected']} of {fr['total']} selected, **{fr['used']} used**, "
        f"{fr['rejected']} rejected"
        + (
            f" ({', '.join(f'{n} {r}' for r, n in fr['rejected_by_reason'].items())})"
            if fr["rejected"]
            else ""
        ),
        f"* filter: {summary['filter']} over the used frames; outlier rejection {fr['outlier_rejection']}",
        "* settings: " + ", ".join(f"{k} {'all' if v is None else v}" for k, v in summary["settings"].items()),
        f"* command: `{summary['command']['line'] or 'calibrate() from Python'}` in `{summary['command']['cwd']}`",
        "* " + provenance_line(summary["provenance"]).replace("\n", ", "),
        "",
        "## Estimate",
        "",
        f"`T_cam_velo` (LiDAR → camera, metres), also in the input's own format as `{native}`:",
        "",
        "```",
        *("  ".join(f"{v: .9f}" for v in row) for row in summary["T_cam_velo"]),
        "```",
        "",
        "As a ROS tf (the LiDAR frame in the camera's optical frame; `--ros-frames` names them):",
        "",
        "```",
        summary["ros_tf"]["ros2"],
        summary["ros_tf"]["ros1"],
        "```",
        "",
        f"Correction of the initial calibration (its estimated decalibration φ̄, LiDAR frame; "
        f"T_cam_velo = T_init · φ̄⁻¹): {_fmt_pose(corr)} — {corr['angle_deg']:.3f}° / "
        f"{corr['translation_m']:.4f} m.",
        "",
        "Spread of the per-frame estimates (a per-axis uncertainty of one frame; the standard error of the "
        "filtered value assumes independent frames, so it is a lower bound):",
        "",
        "| axis | std | σ (MAD) | IQR | standard error |",
        "| --- | --- | --- | --- | --- |",
    ]
    for axis, s in summary["spread"].items():
        cells = ("n/a (one frame)" if s[k] is None else f"{s[k]:.4g}" for k in ("std", "sigma_mad", "iqr",
                                                                              "standard_error"))
        lines.append(f"| {axis} | {' | '.join(cells)} |")
    lines += [line for w in summary.get("warnings", ()) for line in ("", f"> **Warning:** {w}.")]
    if "alignment" in summary:
        lines += ["", *_alignment_md(summary["alignment"])]
    if "reference" in summary:
        ref = summary["reference"]
        lines += [
            "",
            "## Error against the data folder's calibration",
            "",
            "| stage | angle (°) | translation (m) |",
            "| --- | --- | --- |",
        ]
        for st in summary["stages"]:
            lines.append(
                f"| {st['index']} {st['name']} | {st['error']['angle_deg']:.3f} | "
                f"{st['error']['translation_m']:.4f} |"
            )
        lines += [
            "",
            f"Before: {_fmt_pose(ref['error_before'])}.",
            "",
            f"After: {_fmt_pose(ref['error_after'])}.",
        ]
    overlays = [f for f in files if f.startswith("overlays/")]
    if overlays:
        lines += [
            "",
            "## Overlays",
            "",
            "Top: the initial calibration; below: the estimate"
            + (", the data folder's calibration" if "reference" in summary else "")
            + ".",
        ]
        lines += [f"![{Path(f).stem}]({f})" for f in overlays]
    lines += [
        "",
        "Per-frame estimates: `estimates.csv`. Full record: `calibration.yaml` / `calibration.json`.",
        "",
    ]
    return "\n".join(lines)


def write_run(
    run: CalibrationRun,
    summary: dict[str, Any],
    source: Any,
    folder: Path,
    T_reference: np.ndarray | None,
    min_depth: float,
) -> list[str]:
    """Every output file of one run into ``folder`` (an empty, private folder); → their relative names."""
    native = native_calibration_name(source)
    source.write_calibration(run.T_final, folder / native)
    files = [native]
    for _, frame in sorted(run.overlay_frames.items()):
        stages, labels = [run.T_init, run.T_final], ["initial", "estimate"]
        if T_reference is not None:  # OpenCV's font has no degree sign
            labels = [
                f"{label}: {e['angle_deg']:.2f} deg, {100 * e['translation_m']:.1f} cm off"
                for label, e in zip(labels, (_error(T, T_reference) for T in stages), strict=True)
            ]
            stages, labels = [*stages, T_reference], [*labels, "data folder's calibration"]
        if "alignment" in summary:  # the check's score of this very frame, to read beside the picture
            scores = frame_scores([frame], stages, min_depth)[0]
            labels = [f"{label} | edge alignment {v:.3f}" for label, v in zip(labels, scores, strict=True)]
        name = f"overlays/{frame.frame_id.replace('/', '_')}.png"
        plots.draw_overlays(
            frame.image, frame.points, frame.K, stages, labels, folder / name, min_depth=min_depth
        )
        files.append(name)
    atomic_write_text(folder / "estimates.csv", _estimates_csv(run, T_reference))
    files.append("estimates.csv")
    summary["files"] = sorted([*files, "calibration.yaml", "calibration.json", "report.md"])
    atomic_write_text(
        folder / "calibration.yaml",
        "# regnet calibrate: estimated LiDAR -> camera calibration (docs/calibrate.md)\n"
        + yaml.safe_dump(summary, sort_keys=False, allow_unicode=True, default_flow_style=None, width=120),
    )
    atomic_write_text(folder / "calibration.json", json.dumps(summary, indent=2, ensure_ascii=False) + "\n")
    atomic_write_text(folder / "report.md", _report_md(summary, files, native))
    return summary["files"]


def _same_path(a: Path, b: Path) -> bool:
    return os.path.realpath(a) == os.path.realpath(b)


def check_out_dir(out: Path, data: Path, source: Any) -> None:
    """Refuse an output folder that is the input folder or the folder of the input calibration."""
    check_output_path(out, "--out", folder=True)
    forbidden = [(data, "the input folder")]
    forbidden += [
        (p.parent, f"the folder of the input calibration {p.name}") for p in input_calibration_files(source)
    ]
    for path, what in forbidden:
        if _same_path(out, path):
            raise ValueError(
                f"--out {out}: is {what}; calibrate never writes next to its input, choose another folder"
            )
    check_not_source(out, "--out", [source])  # as regnet monitor's --csv: results stay outside the recording


def _next_run_number(out: Path) -> int:
    numbers = [int(m.group(1)) for p in out.iterdir() if (m := RUN_PATTERN.match(p.name))]
    return max(numbers, default=0) + 1


def publish(tmp: Path, out: Path) -> Path:
    """Rename the finished run folder ``tmp`` to the next free ``out/run-NNN``; point ``out/latest`` at it."""
    # mkdtemp and atomic_write_text create owner-only entries; a published run is as readable as any file
    umask = os.umask(0)
    os.umask(umask)
    for path in [tmp, *tmp.rglob("*")]:
        os.chmod(path, (0o777 if path.is_dir() else 0o666) & ~umask)
    while True:
        final = out / f"run-{_next_run_number(out):03d}"
        try:
            os.rename(tmp, final)  # atomic; fails if a concurrent run took the name and filled it
            break
        except OSError:
            if not final.exists():
                raise
    link = out / f".latest.tmp-{os.getpid()}"
    link.unlink(missing_ok=True)
    try:
        os.symlink(final.name, link)
        os.replace(link, out / "latest")
    except OSError as err:  # e.g. a file system without symlinks, or 'latest' is a real folder
        link.unlink(missing_ok=True)
        print(f"{program()} calibrate: note: could not update {out / 'latest'} ({err})", file=sys.stderr)
    return final


# --------------------------------------------------------------------------------------------- CLI


def add_recording_arguments(p: argparse.ArgumentParser, cascade_example: str, init_help: str) -> None:
    """The options ``regnet calibrate`` and ``regnet monitor`` share: cascade, recording, start, frames, device."""
    p.add_argument("--cascade", required=True, type=Path, help=f"cascade file, e.g. {cascade_example}")
    p.add_argument("--data", required=True, type=Path,
                   help="KITTI raw drive folder, KITTI odometry sequence folder or own-rig folder")
    p.add_argument("--init", type=Path, help=init_help)
    p.add_argument("--max-frames", type=int, help="use at most N frames (after --frames-step)")
    p.add_argument("--frames-step", type=int, default=1, help="use every K-th frame (default 1)")
    p.add_argument("--min-points", type=int, default=MIN_POINTS_IN_VIEW,
                   help="leave out frames with fewer LiDAR points in the image under the initial calibration "
                   f"(default {MIN_POINTS_IN_VIEW})")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    add_threads_argument(p)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} calibrate",
        description="Estimate T_cam_velo of a KITTI raw drive, KITTI odometry sequence or own-rig folder "
        "with "
        "a cascade, filtered over the sequence; no ground truth needed. Writes a new DIR/run-NNN folder "
        "(see docs/calibrate.md).",
    )
    add_recording_arguments(
        p,
        cascade_example="conf/cascade/offline.yaml",
        init_help="initial calibration: calib_velo_to_cam.txt, odometry calib.txt, calib.yaml, "
        "calibration.yaml, or a 4x4 in .txt/.npy/.yaml/.json (default: the folder's own)",
    )
    p.add_argument(
        "--inject-decalibration",
        type=float,
        nargs=6,
        metavar=("ROLL", "PITCH", "YAW", "X", "Y", "Z"),
        help="demo/test: start from the initial calibration decalibrated by this φ (degrees, "
        "metres; H_init · φ); the folder's calibration then serves as the reference",
    )
    p.add_argument(
        "--out",
        type=Path,
        help="output folder (default runs/calibrate/<data name>); each run writes a new run-NNN folder in it",
    )
    p.add_argument(
        "--filter",
        default="median",
        choices=METHODS,
        help="temporal filter over the sequence (default median, the paper's best)",
    )
    p.add_argument("--batch-size", type=int, default=8, help="frames per batch (default 8)")
    p.add_argument(
        "--outlier-sigma",
        type=float,
        default=3.5,
        help="reject frames this many robust σ from the median in any axis (default 3.5; 0 = off)",
    )
    p.add_argument(
        "--overlays", type=int, default=3, help="frames to draw before/after overlays of (default 3)"
    )
    p.add_argument(
        "--check-frames",
        type=int,
        default=CHECK_FRAMES,
        help=f"frames to compare the edge alignment of the initial calibration and the estimate on "
        f"(default {CHECK_FRAMES}; 0 = off)",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help=f"exit with status {EXIT_WARNED} when a warning is given (the alignment check's, an initial "
        f"calibration that puts the camera over {MAX_CAMERA_DISTANCE_M:g} m from the LiDAR or points it up, down or "
        f"rolled, a correction beyond the cascade's range, a small crop; the run folder is written all the same), "
        f"so that a script does not deploy the estimate unseen",
    )
    p.add_argument("--ros-frames", nargs=2, metavar=("CAMERA_FRAME", "LIDAR_FRAME"), default=list(ROS_FRAMES),
                   help="the rig's tf frame names (the camera's optical frame, the LiDAR's) for the "
                        "static_transform_publisher commands in calibration.yaml and report.md")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def calibrate(
    cascade: Cascade,
    data: Path,
    out: Path | None = None,
    init: Path | None = None,
    inject: Sequence[float] | None = None,
    *,
    cascade_file: str | None = None,
    method: str = "median",
    batch_size: int = 8,
    max_frames: int | None = None,
    frames_step: int = 1,
    min_points: int = MIN_POINTS_IN_VIEW,
    outlier_sigma: float = 3.5,
    overlays: int = 3,
    check_frames: int = CHECK_FRAMES,
    ros_frames: Sequence[str] = ROS_FRAMES,
    progress: bool = True,
    command: str | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Calibrate the recording ``data`` with ``cascade`` and write a run folder; → (its path, the summary).
    ``command``: the command line, for the records."""
    check_ros_frames(ros_frames)  # before the run, not after it
    data = Path(data)
    try:
        kind = detect_layout(data)
    except DataError as err:
        raise refusal(err, data) from None
    source = open_recording(data, cascade)
    given, out = out, Path(out) if out is not None else Path("runs") / "calibrate" / source.name
    try:
        check_out_dir(out, data, source)
    except ValueError as err:
        if given is None:  # run from inside the recording: the default lands there
            raise ValueError(f"{err} (the default, runs/calibrate/<name> under the working directory; give "
                             "--out)") from None
        raise
    T_folder = np.asarray(source.T_cam_velo, dtype=np.float64)
    init_warnings: list[str] = []
    if init is not None:
        # what it says of itself (another camera?) belongs in the run's records and counts for --strict
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            T_init = read_calibration(init, source)
        for w in caught:
            warnings.warn(w.message, stacklevel=2)
        init_warnings = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
        # the file itself: `--init runs/calibrate/x/latest/...` names this run once it is published
        real = Path(os.path.realpath(init))
        description = str(real) if real == Path(init).absolute() else f"{real} (given as {init})"
    else:
        T_init, description = (
            T_folder.copy(),
            f"the data folder's own ({input_calibration_files(source)[-1]})",
        )
    if inject is not None:
        try:
            T_init = T_init @ transform_from_params(inject)
        except ValueError as err:
            raise ValueError(f"--inject-decalibration: {err}") from None
        description += (
            f", decalibrated by φ = roll {inject[0]}°, pitch {inject[1]}°, yaw {inject[2]}°, "
            f"x {inject[3]} m, y {inject[4]} m, z {inject[5]} m (--inject-decalibration)"
        )
    # now, not only in the summary's warnings: a calibration in cm usually ends in "no usable frame" instead
    warn_if_misplaced(T_init, f"the initial calibration, {description}")
    T_reference = None if np.allclose(T_init, T_folder, rtol=0, atol=1e-9) else T_folder
    if check_frames < 0:
        raise ValueError(f"--check-frames must be >= 0 (0 = off), got {check_frames}")
    indices = select_frames(len(source), frames_step, max_frames)
    run = estimate(
        cascade,
        source,
        T_init,
        indices,
        batch_size=batch_size,
        method=method,
        min_points=min_points,
        outlier_sigma=outlier_sigma,
        overlays=overlays,
        progress=progress,
        data_hint=data,
    )
    min_depth = cascade.experts[0].preprocessing.min_depth
    alignment = alignment_check(run, source, T_reference, min_depth, check_frames, data)
    summary = summarize(
        run,
        cascade=cascade,
        cascade_file=cascade_file,
        data=data,
        kind=kind,
        source=source,
        T_reference=T_reference,
        init_description=description,
        settings={"frames_step": frames_step, "max_frames": max_frames, "min_points": min_points,
                  "outlier_sigma": outlier_sigma, "batch_size": batch_size, "check_frames": check_frames},
        command=command,
        alignment=alignment,
        ros_frames=ros_frames,
    )
    summary["warnings"][:0] = init_warnings
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".run-", suffix=".tmp", dir=out))
    try:
        write_run(run, summary, source, tmp, T_reference, min_depth)
        final = publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final, summary


def print_summary(summary: Mapping[str, Any], folder: Path) -> None:
    fr, corr = summary["frames"], summary["correction"]
    rejected = ", ".join(f"{n} {r}" for r, n in fr["rejected_by_reason"].items())
    print(
        f"{summary['data']['name']} ({summary['data']['kind']}): {fr['selected']} frames, {fr['used']} used, "
        f"{fr['rejected']} rejected{f' ({rejected})' if rejected else ''}; {summary['filter']} filter; "
        f"{summary['time']['ms_per_frame']:.1f} ms/frame on {summary['time']['device']}"
    )
    print("estimated T_cam_velo (LiDAR -> camera, metres):")
    for row in summary["T_cam_velo"]:
        print("  " + "  ".join(f"{v: .9f}" for v in row))
    print(
        f"correction of the initial calibration: {_fmt_pose(corr)} ({corr['angle_deg']:.3f}° / "
        f"{corr['translation_m']:.4f} m)"
    )
    sig = summary["spread"]
    print(
        "per-frame spread (σ from MAD): "
        + (", ".join(f"{a.rsplit('_', 1)[0]} {sig[a]['sigma_mad']:.3g}{'°' if a.endswith('deg') else ' m'}"
                     for a in AXES) if sig[AXES[0]]["sigma_mad"] is not None else "unknown from one frame")
    )
    if "alignment" in summary:
        a = summary["alignment"]
        print(f"edge alignment (no ground truth; higher = better): {alignment_line(a)}: {a['verdict']}")
    if "reference" in summary:
        b, a = summary["reference"]["error_before"], summary["reference"]["error_after"]
        print(
            f"error against the data folder's calibration: before {b['angle_deg']:.3f}° / "
            f"{b['translation_m']:.4f} m, after {a['angle_deg']:.3f}° / {a['translation_m']:.4f} m"
        )
    print(f"wrote {folder} ({', '.join(summary['files'])})")


def main(argv: Sequence[str] | None = None) -> int:
    """``regnet calibrate``; bad input raises ValueError (``regnet`` prints it as one line, exit 2); 0 when
    done, or :data:`EXIT_WARNED` with ``--strict`` when a warning was given (:func:`input_warnings`, the
    alignment check's)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    set_threads(args.threads)
    cascade = Cascade.from_yaml(args.cascade, device=resolve_device(args.device))
    with terminated_as_exit():  # systemctl stop, docker stop, timeout: the half-assembled run folder is removed too
        folder, summary = calibrate(
            cascade,
            args.data,
            args.out,
            args.init,
            args.inject_decalibration,
            cascade_file=str(args.cascade),
            method=args.filter,
            batch_size=args.batch_size,
            max_frames=args.max_frames,
            frames_step=args.frames_step,
            min_points=args.min_points,
            outlier_sigma=args.outlier_sigma,
            overlays=args.overlays,
            check_frames=args.check_frames,
            ros_frames=args.ros_frames,
            progress=not args.quiet,
            command=shlex.join([program(), "calibrate", *argv]),
        )
    print_summary(summary, folder)
    warned = [*summary["warnings"], *filter(None, [summary.get("alignment", {}).get("warning")])]
    for warning in warned:
        print(f"{program()} calibrate: warning: {warning}", file=sys.stderr)
    return EXIT_WARNED if warned and args.strict else 0
