"""KITTI sources: raw "sync" drives and odometry sequences, read with pykitti's parsers.

Calibration convention (both layouts). ``P`` is the 3×4 rectified projection of the chosen camera,
``P = K [I | t]`` with ``t = K⁻¹ P[:, 3]`` the offset of that camera from the rectified camera 0.
``T_cam_velo = [I | t] · X`` with ``X`` the LiDAR → rectified-camera-0 transform, so that
``K · T_cam_velo[:3]`` equals the official projection exactly:

* raw:      ``X = R_rect_00 · [R|T]`` (calib_cam_to_cam.txt, calib_velo_to_cam.txt), i.e. the devkit's
  ``x = P_rect_0i · R_rect_00 · [R|T] · X_velo``;
* odometry: ``X = Tr`` (calib.txt), i.e. ``x = P_i · Tr · X_velo``.

pykitti's ``T_cam2_velo`` takes ``t = (P[0, 3] / P[0, 0], 0, 0)``: it drops the y and z offsets of KITTI's
colour cameras (2011_09_26, camera 2: −0.4 mm and +2.7 mm) and the ``−c_x t_z / f_x`` part of x (−2.3 mm).
This module uses the whole ``K⁻¹ P[:, 3]``, so projecting with (K, T_cam_velo) reproduces the devkit pixel for
pixel.

pykitti.raw's constructor needs ``oxts/`` and ``calib_imu_to_velo.txt``, which many real recordings
lack, so this module calls pykitti's file readers directly and needs only the camera and LiDAR
folders plus the two camera/LiDAR calibration files.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pykitti.utils

from regnet_pl.data.files import (
    IMAGE_SUFFIXES,
    atomic_write_text,
    check_intrinsics,
    check_rigid,
    image_header_size,
    list_by_stem,
    pair_by_stem,
)
from regnet_pl.data.frame import DataError
from regnet_pl.data.paired import PairedFrames

RAW_DRIVE_PATTERN = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\w+)_sync$")
ODOMETRY_CALIB = "calib.txt"
CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"


def read_calib(path: Path, sizes: dict[str, int]) -> dict[str, np.ndarray]:
    """Parse a KITTI ``key: values`` calibration file (pykitti's parser) and check ``sizes`` (key -> count).

    Returns the float64 arrays of all numeric keys; a missing file, a missing key or a wrong number
    of values is a DataError naming the file and the key.
    """
    if not path.is_file():
        raise DataError(f"{path}: missing calibration file")
    try:
        data = pykitti.utils.read_calib_file(str(path))
        keys = [line.split(":", 1)[0].strip() for line in path.read_text().splitlines() if ":" in line]
    except (ValueError, OSError, UnicodeDecodeError) as err:
        raise DataError(
            f"{path}: malformed calibration file, every line must be 'key: values' ({err})"
        ) from err
    # pykitti keeps the last of two lines with one key: an appended line would silently replace the calibration
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise DataError(f"{path}: key(s) {', '.join(map(repr, repeated))} appear more than once")
    for key, count in sizes.items():
        if key not in data:
            raise DataError(f"{path}: missing key {key!r} (or its values are not numbers)")
        if data[key].size != count:
            raise DataError(f"{path}: key {key!r} has {data[key].size} values, expected {count}")
        if not np.isfinite(data[key]).all():
            raise DataError(f"{path}: key {key!r} has NaN/inf values")
    return data


def camera_offset(P: np.ndarray, where: str) -> np.ndarray:
    """4×4 ``[I | K⁻¹ P[:, 3]]``: rectified camera 0 → the camera of projection ``P`` (3×4), metres."""
    K = P[:, :3]
    if abs(np.linalg.det(K)) < 1e-12:
        raise DataError(f"{where}: projection matrix has a singular 3x3 part")
    offset = np.eye(4)
    offset[:3, 3] = np.linalg.solve(K, P[:, 3])
    return offset


def _rigid_from_rows(values: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :] = values.reshape(3, 4)
    return T


def _format_row(key: str, values: np.ndarray) -> str:
    return f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(values, dtype=np.float64).ravel())


def write_velo_to_cam(path: Path | str, T_velo_to_cam: np.ndarray) -> Path:
    """Write a raw ``calib_velo_to_cam.txt`` (R, T: LiDAR → *unrectified* camera 0, metres), atomically.

    ``T_velo_to_cam`` is the 4×4 ``[R|T]`` of that file, not the rectified ``T_cam_velo`` of a source;
    convert with :meth:`KittiRawDrive.velo_to_cam_from_rectified`.
    """
    T = check_rigid(T_velo_to_cam, f"{path}: T_velo_to_cam")
    lines = [
        "calib_time: written by regnet-pl",
        _format_row("R", T[:3, :3]),
        _format_row("T", T[:3, 3]),
        # delta_f / delta_c are in the official files (zero there too); kept for parsers that expect them.
        "delta_f: 0.000000e+00 0.000000e+00",
        "delta_c: 0.000000e+00 0.000000e+00",
    ]
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


def write_odometry_calib(path: Path | str, projections: dict[str, np.ndarray], Tr: np.ndarray) -> Path:
    """Write an odometry ``calib.txt`` atomically: 3×4 ``projections`` (P0..P3), ``Tr`` (LiDAR → cam 0)."""
    T = check_rigid(Tr, f"{path}: Tr")
    lines = [_format_row(key, np.asarray(P).reshape(3, 4)) for key, P in projections.items()]
    lines.append(_format_row("Tr", T[:3, :]))
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


def _check_camera(camera: int) -> int:
    if camera not in (0, 1, 2, 3):
        raise ValueError(
            f"camera: expected 0, 1, 2 or 3 (2 and 3 are KITTI's colour cameras), got {camera!r}"
        )
    return int(camera)


# what `regnet synth` writes into each drive folder (regnet_pl.data.synthetic.writer.MANIFEST)
SYNTHETIC_MANIFEST = "synthetic.json"


def _check_synthetic_complete(folder: Path) -> None:
    """Refuse a drive that `regnet synth` was interrupted writing: its frames on disk are only a part."""
    manifest = folder / SYNTHETIC_MANIFEST
    if not manifest.is_file():
        return
    try:
        complete = json.loads(manifest.read_text()).get("complete")
    except (OSError, ValueError, AttributeError) as err:
        raise DataError(f"{manifest}: unreadable `regnet synth` manifest ({err})") from None
    if complete is not True:
        raise DataError(f"{folder}: `regnet synth` did not finish this drive ({SYNTHETIC_MANIFEST} says complete: "
                        f"{json.dumps(complete)}); run the same regnet synth command again to complete it")


class KittiRawDrive(PairedFrames):
    """One KITTI raw drive, ``<root>/<date>/<date>_drive_<drive>_sync/``, camera ``camera`` + Velodyne.

    Needs ``image_0<camera>/data/*.png``, ``velodyne_points/data/*.bin`` and the date folder's
    ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt``; ``oxts/``, timestamps and
    ``calib_imu_to_velo.txt`` are not used. ``drive`` is e.g. ``"0005"`` (or ``5``) or ``"unknown"``.
    ``crop`` = (height, width), see :mod:`regnet_pl.data.crop`.
    """

    def __init__(
        self,
        root: Path | str,
        date: str,
        drive: str | int,
        camera: int = 2,
        crop: Sequence[int] | None = None,
    ) -> None:
        self.camera = _check_camera(camera)
        self.date = str(date)
        self.drive = f"{drive:04d}" if isinstance(drive, int) else str(drive)
        date_dir = Path(root) / self.date
        self.folder = date_dir / f"{self.date}_drive_{self.drive}_sync"
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: missing folder (KITTI raw drive {self.date} {self.drive})")
        _check_synthetic_complete(self.folder)
        self.cam_to_cam_file = date_dir / CAM_TO_CAM
        self.velo_to_cam_file = date_dir / VELO_TO_CAM

        i = self.camera
        cam = read_calib(self.cam_to_cam_file, {f"P_rect_0{i}": 12, "R_rect_00": 9, f"S_rect_0{i}": 2})
        velo = read_calib(self.velo_to_cam_file, {"R": 9, "T": 3})
        self.P_rect = cam[f"P_rect_0{i}"].reshape(3, 4)
        # a wrong sign or scale here projects every point wrongly and calibrates to a confident wrong answer
        check_intrinsics(self.P_rect[:, :3], f"{self.cam_to_cam_file}: P_rect_0{i}[:, :3]")
        self.R_rect_00 = np.eye(4)
        self.R_rect_00[:3, :3] = cam["R_rect_00"].reshape(3, 3)
        check_rigid(self.R_rect_00, f"{self.cam_to_cam_file}: R_rect_00")
        self.T_velo_to_cam = check_rigid(
            pykitti.utils.transform_from_rot_trans(velo["R"], velo["T"]), f"{self.velo_to_cam_file}: R, T"
        )
        self._offset = camera_offset(self.P_rect, f"{self.cam_to_cam_file}: P_rect_0{i}")
        self.camera_frame = (
            f"rectified camera {i} (image_0{i}, K = P_rect_0{i}[:, :3]): T_cam_velo = [I | K⁻¹ P_rect_0{i}[:, 3]] "
            f"· R_rect_00 · [R|T], [R|T] of {VELO_TO_CAM} being LiDAR → unrectified camera 0; the {VELO_TO_CAM} "
            "written beside holds that [R|T]"
        )
        width, height = cam[f"S_rect_0{i}"]
        if width != int(width) or height != int(height) or width <= 0 or height <= 0:
            raise DataError(
                f"{self.cam_to_cam_file}: S_rect_0{i} = {cam[f'S_rect_0{i}'].tolist()} is not a size"
            )

        image_dir = self.folder / f"image_0{i}" / "data"
        velo_dir = self.folder / "velodyne_points" / "data"
        images, scans = list_by_stem(image_dir, IMAGE_SUFFIXES), list_by_stem(velo_dir, (".bin",))
        stems = pair_by_stem(images, scans, image_dir, velo_dir, dropped_ok=True)
        name = f"{self.date}_drive_{self.drive}"
        super().__init__(
            name=name,
            frame_ids=[f"{name}/{s}" for s in stems],
            image_files=[images[s] for s in stems],
            point_files=[scans[s] for s in stems],
            K=self.P_rect[:, :3],
            T_cam_velo=self._offset @ self.R_rect_00 @ self.T_velo_to_cam,
            image_size=(int(height), int(width)),
            size_source=f"{self.cam_to_cam_file} (S_rect_0{i})",
            crop=crop,
            K_source=f"{self.cam_to_cam_file}, P_rect_0{i}",
        )

    @classmethod
    def from_folder(cls, folder: Path | str, **kwargs: object) -> KittiRawDrive:
        """Open ``<root>/<date>/<date>_drive_<drive>_sync`` given that folder itself."""
        folder = Path(os.path.abspath(folder))
        match = RAW_DRIVE_PATTERN.match(folder.name)
        if match is None:
            raise DataError(f"{folder}: not a KITTI raw drive folder (<date>_drive_<drive>_sync)")
        if folder.parent.name != match.group(1):
            # the constructor rebuilds the path from root, date and drive: it would read another folder's frames
            raise DataError(f"{folder}: a KITTI raw drive folder must sit in its date folder {match.group(1)}/, "
                            f"beside calib_cam_to_cam.txt and calib_velo_to_cam.txt; it sits in {folder.parent}")
        return cls(folder.parent.parent, match.group(1), match.group(2), **kwargs)

    def velo_to_cam_from_rectified(self, T_cam_velo: np.ndarray) -> np.ndarray:
        """The unrectified ``[R|T]`` of calib_velo_to_cam.txt for a rectified ``T_cam_velo`` of this camera.

        Inverts ``T_cam_velo = offset · R_rect_00 · [R|T]``: ``[R|T] = R_rect_00⁻¹ · offset⁻¹ · T_cam_velo``
        (offset = ``[I | K⁻¹ P_rect_0i[:, 3]]``, see the module docstring).
        """
        T = check_rigid(T_cam_velo, "T_cam_velo")
        return np.linalg.inv(self.R_rect_00) @ np.linalg.inv(self._offset) @ T

    def write_calibration(self, T_cam_velo: np.ndarray, path: Path | str) -> Path:
        """Write ``T_cam_velo`` (rectified, this camera) as a raw ``calib_velo_to_cam.txt`` at ``path``."""
        return write_velo_to_cam(path, self.velo_to_cam_from_rectified(T_cam_velo))


class KittiOdometrySequence(PairedFrames):
    """One KITTI odometry sequence, ``<root>/sequences/<NN>/{image_<camera>, velodyne, calib.txt}``.

    K from ``P<camera>``, ``T_cam_velo = [I | K⁻¹ P[:, 3]] · Tr``. The calib file states no image size,
    so the first image's size is the sequence's and every frame must match it.
    """

    def __init__(
        self,
        root: Path | str,
        sequence: str | int,
        camera: int = 2,
        crop: Sequence[int] | None = None,
    ) -> None:
        self.camera = _check_camera(camera)
        self.sequence = f"{sequence:02d}" if isinstance(sequence, int) else str(sequence)
        self.folder = Path(root) / "sequences" / self.sequence
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: missing folder (KITTI odometry sequence {self.sequence})")
        self.calib_file = self.folder / ODOMETRY_CALIB
        i = self.camera
        data = read_calib(self.calib_file, {f"P{i}": 12, "Tr": 12})
        self.projections = {k: data[k].reshape(3, 4) for k in ("P0", "P1", "P2", "P3") if k in data}
        P = self.projections[f"P{i}"]
        check_intrinsics(P[:, :3], f"{self.calib_file}: P{i}[:, :3]")
        self.Tr = check_rigid(_rigid_from_rows(data["Tr"]), f"{self.calib_file}: Tr")
        self._offset = camera_offset(P, f"{self.calib_file}: P{i}")
        self.camera_frame = (
            f"rectified camera {i} (image_{i}, K = P{i}[:, :3]): T_cam_velo = [I | K⁻¹ P{i}[:, 3]] · Tr, Tr of "
            f"{ODOMETRY_CALIB} being LiDAR → rectified camera 0; the {ODOMETRY_CALIB} written beside holds that Tr"
        )

        image_dir, velo_dir = self.folder / f"image_{i}", self.folder / "velodyne"
        images, scans = list_by_stem(image_dir, IMAGE_SUFFIXES), list_by_stem(velo_dir, (".bin",))
        stems = pair_by_stem(images, scans, image_dir, velo_dir)
        first = images[stems[0]]
        name = f"odometry_{self.sequence}"
        super().__init__(
            name=name,
            frame_ids=[f"{name}/{s}" for s in stems],
            image_files=[images[s] for s in stems],
            point_files=[scans[s] for s in stems],
            K=P[:, :3],
            T_cam_velo=self._offset @ self.Tr,
            image_size=image_header_size(first),
            size_source=f"the sequence's first image {first}",
            crop=crop,
            K_source=f"{self.calib_file}, P{i}",
        )

    @classmethod
    def from_folder(cls, folder: Path | str, **kwargs: object) -> KittiOdometrySequence:
        """Open ``<root>/sequences/<NN>`` given that folder itself."""
        folder = Path(os.path.abspath(folder))
        if folder.parent.name != "sequences":
            raise DataError(f"{folder}: a KITTI odometry sequence must sit in a 'sequences' folder")
        return cls(folder.parent.parent, folder.name, **kwargs)

    def tr_from_rectified(self, T_cam_velo: np.ndarray) -> np.ndarray:
        """``Tr`` (LiDAR → rectified camera 0) for a ``T_cam_velo`` of this camera: ``offset⁻¹ · T``."""
        return np.linalg.inv(self._offset) @ check_rigid(T_cam_velo, "T_cam_velo")

    def write_calibration(self, T_cam_velo: np.ndarray, path: Path | str) -> Path:
        """Write ``T_cam_velo`` as an odometry ``calib.txt`` at ``path`` (this sequence's P0..P3, new Tr)."""
        return write_odometry_calib(path, self.projections, self.tr_from_rectified(T_cam_velo))
