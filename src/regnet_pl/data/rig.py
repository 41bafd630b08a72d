"""Own-rig folders (a user's camera + LiDAR), layout detection, and the ``regnet check PATH`` command.

Own-rig layout (documented in docs/own_rig.md)::

    my_rig/
      calib.yaml     K: 3×3 (pixels), T_cam_velo: 4×4 (LiDAR → camera, metres), image_size: [height, width];
                     optionally distortion: [k1, k2, p1, p2, k3] and distortion_model (:mod:`.distortion`)
      images/        <stem>.png | .jpg | .jpeg   (RGB or grey, all image_size)
      points/        <stem>.bin (float32 x,y,z,r like KITTI) | <stem>.npy (N×3 or N×4 float, metres) | <stem>.pcd

Frames pair by file stem, or are the rows of a ``frames.csv`` (:mod:`.pairing`, ``regnet pair``).
:func:`open_source` opens this layout or a KITTI raw drive or KITTI odometry
sequence folder, whichever ``path`` is.
"""

from __future__ import annotations

import argparse
import numbers
import os
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from regnet_pl.data.distortion import MODELS, Distortion, Undistorter
from regnet_pl.data.files import (
    IMAGE_SUFFIXES,
    POINT_SUFFIXES,
    atomic_write_text,
    check_intrinsics,
    check_not_input,
    check_numbers,
    check_point_file_sizes,
    check_rigid,
    frame_files,
    list_by_stem,
    load_yaml,
    pair_by_stem,
    yaml_float,
)
from regnet_pl.data.frame import DataError
from regnet_pl.data.kitti import (
    CAM_TO_CAM,
    ODOMETRY_CALIB,
    RAW_DRIVE_PATTERN,
    KittiOdometrySequence,
    KittiRawDrive,
)
from regnet_pl.data.paired import PairedFrames
from regnet_pl.data.pairing import FRAMES_CSV, IN_ORDER, first_step_back, read_frames_csv
from regnet_pl.exits import program
from regnet_pl.projection import MIN_POINTS_IN_VIEW, points_in_view

RIG_CALIB = "calib.yaml"
RIG_CALIB_KEYS = ("K", "T_cam_velo", "image_size")
RIG_DISTORTION_KEYS = ("distortion", "distortion_model")
KINDS = ("kitti_raw", "kitti_odometry", "own_rig")
# No rig's camera sits this far from its LiDAR (KITTI's camera 2: 0.29 m); a translation in cm or mm puts it tens of
# metres away, where several hundred points still land in the image and the check of points in view passes
MAX_CAMERA_DISTANCE_M = 5.0
# a street camera, seen from an upright LiDAR (or the car): beyond these it does not see the street ahead
MAX_CAMERA_TILT_DEG = 60.0
MAX_CAMERA_ROLL_DEG = 45.0
# what a calibration that puts (almost) no point into the image is most often
T_CAM_VELO_HINT = ("is T_cam_velo LiDAR → camera, in metres, into the camera's optical frame (z forward, x right, "
                   "y down)?")


def _check_image_size(size: object, where: str) -> tuple[int, int]:
    ok = isinstance(size, list | tuple) and len(size) == 2
    ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
    if not ok:
        raise DataError(
            f"{where}: image_size must be [height, width] in pixels (two positive integers), got {size!r}"
        )
    return int(size[0]), int(size[1])


class RigCalibration(NamedTuple):
    """An own rig's calib.yaml: K 3×3 (pixels), T_cam_velo 4×4 (LiDAR → camera, metres), image_size (height,
    width) and the lens distortion (None: the images are pinhole ones)."""

    K: np.ndarray
    T_cam_velo: np.ndarray
    image_size: tuple[int, int]
    distortion: Distortion | None = None


def read_rig_calib(path: Path | str) -> RigCalibration:
    """The calibration in an own rig's calib.yaml."""
    path = Path(path)
    if not path.is_file():
        other = next((p for p in (path.with_suffix(".yml"), path.with_suffix(".json")) if p.is_file()), None)
        found = f" ({other.name} is there: rename it {path.name})" if other is not None else ""
        raise DataError(f"{path}: missing calibration file{found}")
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a mapping with keys K, T_cam_velo, image_size")
    unknown = sorted(str(k) for k in data if k not in RIG_CALIB_KEYS + RIG_DISTORTION_KEYS)
    for key in RIG_CALIB_KEYS:
        if key not in data:
            also = f" (it has {', '.join(map(repr, unknown))}, which nothing reads)" if unknown else ""
            raise DataError(f"{path}: missing key {key!r}{also}")
    if unknown:
        # a key read by nothing is a typo or a promise the reader does not keep (distortion above all)
        hint = (" Write the lens distortion as distortion: [k1, k2, p1, p2, k3] (OpenCV's order) and, for another "
                f"model, distortion_model: one of {', '.join(MODELS)} (docs/own_rig.md)"
                if any("dist" in k.lower() or k in ("D", "k1") for k in unknown) else "")
        raise DataError(f"{path}: unknown key(s) {', '.join(map(repr, unknown))}; a calib.yaml holds only "
                        f"{', '.join(RIG_CALIB_KEYS + RIG_DISTORTION_KEYS)}.{hint}")
    K = check_intrinsics(data["K"], str(path))
    check_numbers(data["T_cam_velo"], f"{path}: T_cam_velo")
    try:
        T = np.asarray(data["T_cam_velo"], dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: T_cam_velo must be a 4x4 matrix of numbers, four rows of four; got "
                        f"{data['T_cam_velo']!r}") from err
    T = check_rigid(T, f"{path}: T_cam_velo")
    distortion = None
    if "distortion" in data:
        distortion = Distortion.parse(data.get("distortion_model", "plumb_bob"), data["distortion"], str(path))
    elif "distortion_model" in data:
        raise DataError(f"{path}: distortion_model without distortion coefficients; give distortion: [...]")
    return RigCalibration(K, T, _check_image_size(data["image_size"], str(path)), distortion)


def write_rig_calib(
    path: Path | str, K: np.ndarray, T_cam_velo: np.ndarray, image_size: tuple[int, int],
    distortion: Distortion | None = None,
) -> Path:
    """Write an own-rig calib.yaml atomically (values round-trip exactly: Python's shortest float repr)."""
    path = Path(path)
    K = check_intrinsics(K, f"{path}: K")
    T = check_rigid(T_cam_velo, f"{path}: T_cam_velo")
    # NumPy's integers are ints here; a float, bool or text is refused as read_rig_calib refuses it (int() wrote
    # 48.9 as 48, True as 1)
    size = ([int(v) if isinstance(v, numbers.Integral) and not isinstance(v, bool) else v for v in image_size]
            if isinstance(image_size, list | tuple | np.ndarray) else image_size)
    height, width = _check_image_size(size, f"{path}: image_size")

    def rows(M: np.ndarray) -> str:
        return "".join("  - [" + ", ".join(yaml_float(v) for v in row) + "]\n" for row in M)

    text = (
        "# regnet-pl own-rig calibration (docs/own_rig.md)\n"
        "# K: camera intrinsics, pixels. T_cam_velo: LiDAR -> camera, metres. image_size: [height, width].\n"
        f"K:\n{rows(K)}T_cam_velo:\n{rows(T)}image_size: [{height}, {width}]\n"
    )
    if distortion is not None:
        distortion = Distortion.parse(distortion.model, list(distortion.coefficients), f"{path}: distortion")
        text += (f"distortion_model: {distortion.model}\n"
                 f"distortion: [{', '.join(yaml_float(v) for v in distortion.coefficients)}]\n")
    return atomic_write_text(path, text)


class OwnRigFolder(PairedFrames):
    """An own-rig folder (see the module docstring): ``images/``, ``points/``, ``calib.yaml``.

    ``crop`` = (height, width), see :mod:`regnet_pl.data.crop`.
    """

    def __init__(self, root: Path | str, crop: Sequence[int] | None = None) -> None:
        self.folder = Path(root)
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: missing folder")
        self.calib_file = self.folder / RIG_CALIB
        K, T, image_size, self.distortion = read_rig_calib(self.calib_file)
        self.camera_frame = f"the camera of {RIG_CALIB}, " + (
            f"its images undistorted with {RIG_CALIB}'s distortion" if self.distortion is not None
            else f"its images as they are ({RIG_CALIB} states no distortion)"
        )
        image_dir, point_dir = self.folder / "images", self.folder / "points"
        self.frames_file = self.folder / FRAMES_CSV if (self.folder / FRAMES_CSV).is_file() else None
        if self.frames_file is not None:  # paired by time stamps (regnet pair)
            pairs = read_frames_csv(self.frames_file, image_dir, point_dir)
        else:
            images, scans = list_by_stem(image_dir, IMAGE_SUFFIXES), list_by_stem(point_dir, POINT_SUFFIXES)
            try:
                pairs = [(images[s], scans[s]) for s in pair_by_stem(images, scans, image_dir, point_dir)]
            except DataError as err:
                if images and scans and not set(images) & set(scans):  # no stem in common: named by their times?
                    raise DataError(f"{err}; files named by their time stamps pair with `regnet pair "
                                    f"{self.folder}` (docs/own_rig.md)") from None
                raise
            back = first_step_back([image.stem for image, _ in pairs])
            if back is not None:  # "10" sorts before "9": frame numbers that are not zero-padded
                warnings.warn(f"{image_dir}: frames are ordered by file stem as strings, and {pairs[back - 1][0].stem} "
                              f"comes before {pairs[back][0].stem}: zero-pad the numbers ({IN_ORDER})", stacklevel=2)
        name = Path(os.path.abspath(self.folder)).name
        super().__init__(
            name=name,
            frame_ids=[f"{name}/{image.stem}" for image, _ in pairs],
            image_files=[image for image, _ in pairs],
            point_files=[scan for _, scan in pairs],
            K=K,
            T_cam_velo=T,
            image_size=image_size,
            size_source=f"{self.calib_file} (image_size)",
            crop=crop,
            K_source=str(self.calib_file),
            undistort=None if self.distortion is None else Undistorter(K, self.distortion, image_size,
                                                                       str(self.calib_file)),
        )

    def write_calibration(self, T_cam_velo: np.ndarray, path: Path | str) -> Path:
        """Write ``T_cam_velo`` as a calib.yaml at ``path``, with this rig's K, image size (uncropped) and
        distortion."""
        return write_rig_calib(path, self.calib_K, T_cam_velo, self.calib_image_size, self.distortion)


def recordings_in(folder: Path) -> list[str]:
    """The recording folders in ``folder`` (drives, sequences, own rigs), and the drives of its KITTI raw date
    folders (a KITTI raw root, regnet synth's --out), as names relative to ``folder``."""
    inside = sorted(p.name for p in folder.iterdir() if p.is_dir() and (
        RAW_DRIVE_PATTERN.match(p.name) or (p / RIG_CALIB).is_file() or (p / ODOMETRY_CALIB).is_file()))
    return inside + sorted(f"{d.name}/{p.name}" for d in folder.iterdir() if (d / CAM_TO_CAM).is_file()
                           for p in d.iterdir() if RAW_DRIVE_PATTERN.match(p.name))


def detect_layout(path: Path | str) -> str:
    """Which of :data:`KINDS` the folder ``path`` is; a DataError says what it looks like otherwise."""
    path = Path(os.path.abspath(path))
    if path.is_file():
        raise DataError(f"{path}: a file; pass the folder of a recording (a drive, sequence or own-rig folder)")
    if not path.is_dir():
        raise DataError(f"{path}: missing folder")
    if RAW_DRIVE_PATTERN.match(path.name):
        return "kitti_raw"
    if (path / "velodyne").is_dir() and not (path / ODOMETRY_CALIB).is_file() and (
            (path / RIG_CALIB).is_file() or (path / "images").is_dir()):
        raise DataError(f"{path}: an own-rig folder ({RIG_CALIB} or images/) with its scans in velodyne/: an own "
                        "rig keeps them in points/ (rename the folder; docs/own_rig.md)")
    if (path / RIG_CALIB).is_file() and not (path / "velodyne").is_dir() and (
            (path / "images").is_dir() or (path / "points").is_dir()):
        return "own_rig"  # a calib.txt beside them is a note of the user's, not an odometry sequence's
    if (path / ODOMETRY_CALIB).is_file() or (path / "velodyne").is_dir():
        return "kitti_odometry"
    if (path / RIG_CALIB).is_file() or (path / "images").is_dir() or (path / "points").is_dir():
        return "own_rig"
    if (path / CAM_TO_CAM).is_file():
        drives = sorted(p.name for p in path.iterdir() if RAW_DRIVE_PATTERN.match(p.name))
        raise DataError(
            f"{path}: a KITTI raw date folder; pass one drive folder in it: {', '.join(drives) or 'none'}"
        )
    if (path / "sequences").is_dir():
        raise DataError(
            f"{path}: a KITTI odometry root; pass one sequence folder, e.g. {path / 'sequences' / '00'}"
        )
    inside = recordings_in(path)
    hint = f"; it holds recording folders: pass one of {', '.join(inside[:5])}{', …' * (len(inside) > 5)}" \
        if inside else ""
    raise DataError(
        f"{path}: unknown layout; expected a KITTI raw drive folder (<date>_drive_<NNNN>_sync), a KITTI "
        f"odometry sequence folder (calib.txt, image_2/, velodyne/) or an own-rig folder "
        f"({RIG_CALIB}, images/, points/; see docs/own_rig.md){hint}"
    )


def input_calibration_files(source: PairedFrames) -> list[Path]:
    """The calibration files the source was opened from (never to be written)."""
    if isinstance(source, KittiRawDrive):
        return [source.cam_to_cam_file, source.velo_to_cam_file]
    return [source.calib_file]


def check_not_source(path: Path | str, option: str, sources: Sequence[PairedFrames],
                     files: Sequence[Path | str] = ()) -> None:
    """:func:`~regnet_pl.data.files.check_not_input` against the sources' folders and calibration files, and
    ``files`` (other inputs: a cascade, its checkpoints, a perturbation CSV)."""
    calib = [f for s in sources for f in input_calibration_files(s)]
    check_not_input(path, option, files=[*calib, *files], folders=[s.folder for s in sources])


def open_source(
    path: Path | str, camera: int = 2, crop: Sequence[int] | None = None
) -> KittiRawDrive | KittiOdometrySequence | OwnRigFolder:
    """Open ``path`` as whichever source its layout is (each a FrameSource with ``write_calibration``).

    ``camera`` applies to KITTI only (a rig has one camera).
    """
    kind = detect_layout(path)
    if kind == "kitti_raw":
        return KittiRawDrive.from_folder(path, camera=camera, crop=crop)
    if kind == "kitti_odometry":
        return KittiOdometrySequence.from_folder(path, camera=camera, crop=crop)
    return OwnRigFolder(path, crop=crop)


@dataclass
class CheckReport:
    """What ``regnet check`` found: the layout, the opened source (None if it failed), problems, warnings."""

    path: Path
    kind: str | None = None
    source: PairedFrames | None = None
    frames_checked: int = 0
    # frame index → (frame id, LiDAR points in the image at CHECK_MIN_DEPTH or further), frames that loaded
    in_view: dict[int, tuple[str, int]] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


CHECK_MIN_DEPTH = 1.0  # metres: the DataModule's and the shipped experts' min_depth


def camera_attitude_deg(R_up_cam: np.ndarray) -> tuple[float, float]:
    """(tilt, roll) in degrees of a camera whose axes are the columns of ``R_up_cam`` in a frame with z up:
    tilt is the optical axis's elevation (> 0 up), roll the angle of the image's x axis from the horizontal
    (0 with the image's y axis down, ±180 upside down)."""
    tilt = np.degrees(np.arcsin(np.clip(R_up_cam[2, 2], -1.0, 1.0)))
    roll = np.degrees(np.arctan2(-R_up_cam[2, 0], -R_up_cam[2, 1]))
    return float(tilt), float(roll)


def attitude_problem(R_up_cam: np.ndarray, up: str) -> str | None:
    """What is implausible about a street camera's attitude (axes: columns of ``R_up_cam``, ``up``: the frame
    whose z is up), or None: pointed more than MAX_CAMERA_TILT_DEG up or down, or rolled more than
    MAX_CAMERA_ROLL_DEG. It is what an inverted T_cam_velo or a camera body frame (x forward) looks like."""
    tilt, roll = camera_attitude_deg(R_up_cam)
    if abs(tilt) > MAX_CAMERA_TILT_DEG:
        return (f"T_cam_velo points the camera {abs(tilt):.0f}° {'up' if tilt > 0 else 'down'} with {up} "
                f"(at most {MAX_CAMERA_TILT_DEG:g}° for a street to be in view)")
    if abs(roll) > MAX_CAMERA_ROLL_DEG:
        return (f"T_cam_velo rolls the camera {abs(roll):.0f}° about its optical axis with {up} (at most "
                f"{MAX_CAMERA_ROLL_DEG:g}°; 180° is upside down)")
    return None


def mounting_problem(T_cam_velo: np.ndarray) -> str | None:
    """What is wrong with ``T_cam_velo`` (LiDAR → camera, metres) whatever the frames show, or None."""
    distance = float(np.linalg.norm(np.asarray(T_cam_velo, dtype=np.float64)[:3, 3]))
    if distance <= MAX_CAMERA_DISTANCE_M:
        return None
    return (f"T_cam_velo puts the camera {distance:.2f} m from the LiDAR, expected at most {MAX_CAMERA_DISTANCE_M:g} m "
            f"(KITTI's: 0.29 m): is its translation in cm or mm? The paper's widest expert corrects 1.5 m")


def calibration_problems(T_cam_velo: np.ndarray) -> tuple[str | None, str | None]:
    """(mounting, attitude): what :func:`mounting_problem` finds wrong with ``T_cam_velo`` (LiDAR → camera,
    metres), and what :func:`attitude_problem` says of its camera with the LiDAR upright, with the hint to
    check the transform's direction and frames; None for each that is fine."""
    attitude = attitude_problem(np.asarray(T_cam_velo, dtype=np.float64)[:3, :3].T, "the LiDAR upright")
    return mounting_problem(T_cam_velo), f"{attitude}: {T_CAM_VELO_HINT}" if attitude else None


def ground_truth_warnings(source: PairedFrames, folder: Path | str, said: set[Path] | None = None) -> list[str]:
    """The warnings for a source whose ``T_cam_velo`` is taken as the truth (training, evaluation), naming its
    calibration file: :func:`calibration_problems`. ``said``: calibration files already warned of (the drives of a
    KITTI date share one), left out and added to."""
    calib = input_calibration_files(source)[-1]
    if said is not None and calib in said:
        return []
    if said is not None:
        said.add(calib)
    mounting, attitude = calibration_problems(source.T_cam_velo)
    return ([f"{calib}: {mounting}; `regnet check {folder}` lists it"] * (mounting is not None)
            + [f"{calib}: {attitude} `regnet check {folder} --overlays DIR` shows it"] * (attitude is not None))


def inspect_folder(
    path: Path | str,
    camera: int | None = None,
    crop: Sequence[int] | None = None,
    max_frames: int | None = None,
    progress: bool = False,
) -> CheckReport:
    """Open ``path`` and load every frame (or the first ``max_frames``), collecting each problem found.

    ``camera``: the KITTI camera (default 2); a ValueError for an own-rig folder, which has one."""
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--max-frames must be >= 1 (leave it out to check every frame), got {max_frames}")
    report = CheckReport(Path(path))
    source, size_error = None, None
    # the warnings of opening: the distortion's, and the point files' (compressed PCDs) that training gives
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            report.kind = detect_layout(path)
            if camera is not None and report.kind == "own_rig":
                # checking the one camera under another's name said "ok" of a camera that is not there
                raise ValueError(f"--camera {camera}: {path} is an own-rig folder, which has one camera (--camera "
                                 "picks one of a KITTI drive's)")
            source = open_source(path, camera=2 if camera is None else camera, crop=crop)
            try:
                check_point_file_sizes(source.point_files)
            except DataError as err:  # a truncated file: a problem, named once (its frame would name it too)
                size_error = str(err)
        except DataError as err:
            report.problems.append(str(err))
        finally:
            report.warnings.extend(str(w.message) for w in caught)
    if source is None:
        return report
    report.source = source
    calib = input_calibration_files(source)[-1]
    mounting, attitude = calibration_problems(source.T_cam_velo)
    if mounting:
        report.problems.append(f"{calib}: {mounting}")
    # a warning, not a problem: a LiDAR may be mounted tilted, and a camera rotated on purpose
    if attitude:
        report.warnings.append(f"{calib}: {attitude} An inverted T_cam_velo still puts thousands of a 360° LiDAR's "
                               "points into the image: look at the --overlays")
    n = len(source) if max_frames is None else min(len(source), max_frames)
    for i in tqdm(range(n), desc=f"checking {source.name}", unit="frame", disable=not progress):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                frame = source[i]
                count = points_in_view(frame.points, frame.K, frame.T_cam_velo, frame.image_size, CHECK_MIN_DEPTH)
                report.in_view[i] = (frame.frame_id, count)
            except DataError as err:
                report.problems.append(str(err))
        report.warnings.extend(str(w.message) for w in caught)
    report.frames_checked = n
    if size_error is not None and size_error not in report.problems:  # in a frame past --max-frames
        report.problems.append(size_error)
    frames_file = getattr(source, "frames_file", None)
    if frames_file is not None:
        listed = {p.name for p in source.image_files} | {p.name for p in source.point_files}
        unlisted = [p.name for d, suffixes in (("images", IMAGE_SUFFIXES), ("points", POINT_SUFFIXES))
                    for p in frame_files(source.folder / d, suffixes) if p.name not in listed]
        if unlisted:  # a fast camera leaves images out; a file added after regnet pair is left out too
            report.notes.append(f"{len(unlisted)} files in images/ and points/ are not in {frames_file.name} "
                                f"(e.g. {unlisted[0]}); `regnet pair {source.folder} --force` pairs again")
    in_view = dict(report.in_view.values())
    sparse = [f for f, count in in_view.items() if count < MIN_POINTS_IN_VIEW]
    if sparse:
        # regnet calibrate and monitor leave these frames out: a T off in units or frame puts ~100 points in view
        what = (f"{len(sparse)} of {len(in_view)} frames ({', '.join(sparse[:3])}{', ...' if len(sparse) > 3 else ''})"
                f" have fewer than {MIN_POINTS_IN_VIEW} LiDAR points in the image under T_cam_velo (at most "
                f"{max(in_view[f] for f in sparse)}, {CHECK_MIN_DEPTH:g} m or further); regnet calibrate and "
                "monitor leave them out")
        if len(sparse) == len(in_view):
            report.problems.append(f"{source.name}: {what}: {T_CAM_VELO_HINT}")
        else:
            report.warnings.append(f"{source.name}: {what}")
    return report


def overlay_frames(report: CheckReport, count: int) -> list[int]:
    """Indices of up to ``count`` frames that loaded, spread evenly over the checked ones (first and last
    included), for :func:`write_check_overlays`."""
    loaded = sorted(report.in_view)
    if not loaded or count < 1:
        return []
    picks = np.linspace(0, len(loaded) - 1, min(count, len(loaded))).round().astype(int)
    return [loaded[i] for i in dict.fromkeys(picks.tolist())]


def write_check_overlays(report: CheckReport, out: Path, count: int) -> list[Path]:
    """The LiDAR points drawn on ``count`` frames' images under the folder's own T_cam_velo, one PNG per frame
    in ``out``, named by frame id: the look that tells a wrong axis, sign or unit at once (paper Fig. 1)."""
    from regnet_pl import plots  # matplotlib's import costs ~0.5 s; only --overlays needs it

    source = report.source
    if source is None:
        return []
    calib = input_calibration_files(source)[-1].name
    undistorted = " (undistorted)" if getattr(source, "distortion", None) is not None else ""
    written = []
    for i in overlay_frames(report, count):
        frame = source[i]
        frame_id, count = report.in_view[i]
        label = f"{calib}: {count} points in view{undistorted}"  # the frame id names the file
        name = frame_id.replace("/", "_") + ".png"
        written.append(plots.draw_overlays(frame.image, frame.points, frame.K, [frame.T_cam_velo], [label],
                                           out / name, min_depth=CHECK_MIN_DEPTH))
    return written


def check_folder(path: Path | str) -> list[str]:
    """Problems with the data folder ``path`` (own rig, KITTI raw drive or odometry sequence); [] = usable."""
    return inspect_folder(path).problems


def _print_some(title: str, lines: list[str], limit: int = 20) -> None:
    print(f"{title} ({len(lines)}):")
    for line in lines[:limit]:
        print(f"  - {line}")
    if len(lines) > limit:
        print(f"  ... and {len(lines) - limit} more")


def main(argv: Sequence[str] | None = None) -> int:
    """``regnet check PATH``: say what the folder is and what is wrong with it; exit 1 on problems."""
    parser = argparse.ArgumentParser(
        prog=f"{program()} check",
        description="Check an own-rig folder, KITTI raw drive folder or KITTI odometry sequence folder.",
    )
    parser.add_argument("path", type=Path, help="the folder to check")
    parser.add_argument("--camera", type=int, help="KITTI camera index (default: 2; an own rig has one camera)")
    parser.add_argument(
        "--crop", type=int, nargs=2, metavar=("HEIGHT", "WIDTH"), help="crop to check, pixels"
    )
    parser.add_argument("--max-frames", type=int, help="load only the first N frames (default: all)")
    parser.add_argument("--overlays", type=Path, metavar="DIR",
                        help="also draw the LiDAR points on a few frames' images under the folder's calibration, "
                             "one PNG per frame in DIR (outside the folder checked)")
    parser.add_argument("--overlay-frames", type=int, metavar="N",
                        help="frames to draw with --overlays, spread over the sequence (default 3)")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    # bad values and places are one line, as in every other tool (regnet's ValueError handler), not the usage
    if args.overlay_frames is not None and args.overlays is None:
        raise ValueError("--overlay-frames needs --overlays DIR")
    if args.overlay_frames is not None and args.overlay_frames < 1:
        raise ValueError(f"--overlay-frames must be >= 1, got {args.overlay_frames}")
    if args.overlays is not None:
        check_not_input(args.overlays, "--overlays", folders=[args.path])
        # found before the check runs, not after it (the first existing folder on the way must be a folder)
        existing = next(p for p in (args.overlays, *args.overlays.parents) if p.exists() or p == Path(p.anchor))
        if not existing.is_dir():
            raise ValueError(f"--overlays {args.overlays}: {existing} is a file, not a folder")
    report = inspect_folder(  # a ValueError is a bad option value (camera, crop); bad data are problems
        args.path,
        camera=args.camera,
        crop=args.crop,
        max_frames=args.max_frames,
        progress=sys.stderr.isatty(),
    )
    print(f"path:       {report.path}")
    print(f"kind:       {report.kind or 'unknown'}")
    source = report.source
    if source is not None:
        print(f"name:       {source.name}")
        listed = f", listed in {source.frames_file.name}" if getattr(source, "frames_file", None) else ""
        # a frame that failed is checked, not loaded: "3 loaded" above its own problem said it read well
        loaded = len(report.in_view)
        checked = f"{report.frames_checked} checked, " if loaded != report.frames_checked else ""
        print(f"frames:     {len(source)} ({checked}{loaded} loaded{listed})")
        print(f"image size: {source.image_size[0]}x{source.image_size[1]} (height x width)", end="")
        print(
            f", cropped from {source.calib_image_size[0]}x{source.calib_image_size[1]}" if source.crop else ""
        )
        with np.printoptions(precision=6, suppress=True):
            print("K (pixels):\n" + "\n".join("  " + line for line in str(source.K).splitlines()))
            print("T_cam_velo (LiDAR -> camera, metres):")
            print("\n".join("  " + line for line in str(source.T_cam_velo).splitlines()))
        distortion = getattr(source, "distortion", None)
        if distortion is not None:
            print(f"distortion: {distortion.model} {list(distortion.coefficients)} (images undistorted to the "
                  f"pinhole camera of {RIG_CALIB}'s K, {100 * source.undistort.valid_fraction:.0f} % of them with "
                  "camera pixels)")
    if report.in_view:
        counts = np.array([count for _, count in report.in_view.values()])
        print(f"in view:    median {int(np.median(counts))} LiDAR points per frame in the image under T_cam_velo "
              f"(min {counts.min()}, max {counts.max()}; {CHECK_MIN_DEPTH:g} m or further)")
    if args.overlays is not None:
        written = write_check_overlays(report, args.overlays, args.overlay_frames or 3)
        print(f"overlays:   {args.overlays}: " + (", ".join(p.name for p in written) or "none (no frame loaded)"))
    for note in report.notes:
        print(f"note:       {note}")
    if report.warnings:
        _print_some("warnings", report.warnings)
    if report.problems:
        _print_some("problems", report.problems)
        return 1
    print("ok: no problems found")
    return 0
