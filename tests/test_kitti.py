"""KITTI raw and odometry sources on the real sample: values against an independent parse, bad input."""

from __future__ import annotations

import json
import shutil
import warnings
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from regnet_pl.data.files import _grey_to_rgb8, image_header_size
from regnet_pl.data.frame import DataError, Frame, FrameSource
from regnet_pl.data.kitti import (
    KittiOdometrySequence,
    KittiRawDrive,
    write_odometry_calib,
    write_velo_to_cam,
)

DATE = "2011_09_26"
DRIVE = "unknown"


def parse_calib_text(path: Path) -> dict[str, np.ndarray]:
    """Oracle: the KITTI 'key: v v v' text, parsed without pykitti, float64."""
    out = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        try:
            out[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            pass  # calib_time
    return out


def reference_T_cam_velo(date_dir: Path, camera: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, T_cam_velo, P·R_rect·[R|T]) built with plain numpy from the sample's text files."""
    cam = parse_calib_text(date_dir / "calib_cam_to_cam.txt")
    velo = parse_calib_text(date_dir / "calib_velo_to_cam.txt")
    P = cam[f"P_rect_0{camera}"].reshape(3, 4)
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    Rt = np.eye(4)
    Rt[:3, :3] = velo["R"].reshape(3, 3)
    Rt[:3, 3] = velo["T"]
    K = P[:, :3]
    offset = np.eye(4)
    offset[:3, 3] = np.linalg.inv(K) @ P[:, 3]
    return K, offset @ R_rect @ Rt, P @ R_rect @ Rt


@pytest.fixture(scope="module")
def drive(kitti_sample_root: Path) -> KittiRawDrive:
    return KittiRawDrive(kitti_sample_root, DATE, DRIVE)


def make_drive(src_root: Path, dst_root: Path, n_frames: int = 2) -> Path:
    """A copy of the sample drive under dst_root: calib files copied, the first frames symlinked."""
    src_date, dst_date = src_root / DATE, dst_root / DATE
    dst_date.mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        shutil.copy(src_date / name, dst_date / name)
    folder = dst_date / f"{DATE}_drive_{DRIVE}_sync"
    for sub, ext in (("image_02/data", ".png"), ("velodyne_points/data", ".bin")):
        (folder / sub).mkdir(parents=True)
        for i in range(n_frames):
            name = f"{i:010d}{ext}"
            (folder / sub / name).symlink_to(src_date / f"{DATE}_drive_{DRIVE}_sync" / sub / name)
    return folder


def replace_file(path: Path, data: bytes) -> None:
    path.unlink()
    path.write_bytes(data)


def edit_calib(path: Path, key: str, new_line: str | None) -> None:
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith(f"{key}:")]
    if new_line is not None:
        lines.append(new_line)
    path.write_text("\n".join(lines) + "\n")


# --- the real sample ------------------------------------------------------------------------------


def test_calibration_equals_independent_parse(drive: KittiRawDrive, kitti_sample_root: Path) -> None:
    K, T, _ = reference_T_cam_velo(kitti_sample_root / DATE)
    assert drive.K.dtype == np.float64 and drive.T_cam_velo.dtype == np.float64
    np.testing.assert_allclose(drive.K, K, rtol=0, atol=1e-12)
    np.testing.assert_allclose(drive.T_cam_velo, T, rtol=0, atol=1e-12)


def test_K_T_reproduce_the_devkit_projection(drive: KittiRawDrive, kitti_sample_root: Path) -> None:
    """K·T_cam_velo must equal P_rect_02·R_rect_00·[R|T] (pykitti's x-only baseline would not)."""
    _, _, P_full = reference_T_cam_velo(kitti_sample_root / DATE)
    np.testing.assert_allclose(drive.K @ drive.T_cam_velo[:3], P_full, rtol=0, atol=1e-9)


def test_camera_3(kitti_sample_root: Path) -> None:
    # Camera 3's image folder is absent from the sample: the calibration parses, then the folder is missing.
    with pytest.raises(DataError, match=r"image_03/data: missing folder"):
        KittiRawDrive(kitti_sample_root, DATE, DRIVE, camera=3)


def test_frames(drive: KittiRawDrive, kitti_sample_root: Path) -> None:
    assert isinstance(drive, FrameSource)
    assert len(drive) == 10 and drive.image_size == (375, 1242) and drive.name == "2011_09_26_drive_unknown"
    assert not (drive.folder / "oxts").exists()  # loads without oxts/ and timestamps
    frame = drive[-1]
    assert isinstance(frame, Frame)
    assert frame.frame_id == "2011_09_26_drive_unknown/0000000009"
    assert frame.image.shape == (375, 1242, 3) and frame.image.dtype == np.uint8
    raw = np.fromfile(drive.folder / "velodyne_points/data/0000000009.bin", dtype="<f4").reshape(-1, 4)
    assert frame.points.dtype == np.float32
    np.testing.assert_array_equal(frame.points, raw)
    png = np.asarray(Image.open(drive.folder / "image_02/data/0000000009.png").convert("RGB"))
    np.testing.assert_array_equal(frame.image, png)
    with pytest.raises(IndexError):
        drive[10]


def test_drive_number_and_from_folder(kitti_sample_root: Path, drive: KittiRawDrive) -> None:
    with pytest.raises(DataError, match="2011_09_26_drive_0005_sync: missing folder"):
        KittiRawDrive(kitti_sample_root, DATE, 5)
    same = KittiRawDrive.from_folder(drive.folder)
    np.testing.assert_array_equal(same.T_cam_velo, drive.T_cam_velo)
    assert same.frame_ids == drive.frame_ids


def test_regression_a_drive_folder_outside_its_date_folder_read_another_drive(kitti_sample_root: Path,
                                                                               tmp_path: Path) -> None:
    """from_folder rebuilt <root>/<date>/<drive> from the name: a copy of the drive in scratch/ beside the date
    folder was checked and calibrated with the frames of the date folder's drive, without a word."""
    folder = make_drive(kitti_sample_root, tmp_path)
    stray = tmp_path / "scratch" / folder.name
    shutil.copytree(folder, stray)
    with pytest.raises(DataError, match=rf"{stray}: a KITTI raw drive folder must sit in its date folder {DATE}/, "
                                        rf"beside calib_cam_to_cam.txt and calib_velo_to_cam.txt; it sits in "
                                        rf"{stray.parent}"):
        KittiRawDrive.from_folder(stray)


# --- bad input ------------------------------------------------------------------------------------


def test_missing_calib_file(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    (folder.parent / "calib_velo_to_cam.txt").unlink()
    with pytest.raises(DataError, match=r"calib_velo_to_cam.txt: missing calibration file"):
        KittiRawDrive(tmp_path, DATE, DRIVE)


@pytest.mark.parametrize(
    ("key", "line", "message"),
    [
        ("P_rect_02", None, r"calib_cam_to_cam.txt: missing key 'P_rect_02'"),
        ("P_rect_02", "P_rect_02: 1 2 3", r"calib_cam_to_cam.txt: key 'P_rect_02' has 3 values, expected 12"),
        ("S_rect_02", None, r"calib_cam_to_cam.txt: missing key 'S_rect_02'"),
        ("R_rect_00", "R_rect_00: 1 0 0 0 2 0 0 0 1", r"calib_cam_to_cam.txt: R_rect_00: rotation part"),
        ("R_rect_00", "R_rect_00: nan 0 0 0 1 0 0 0 1", r"key 'R_rect_00' has NaN/inf"),
        # regressions: both were accepted and calibrated to a confident wrong answer (45° off)
        ("P_rect_02", "P_rect_02: -721.5 0 609.6 44.86 0 721.5 172.9 0.2164 0 0 1 0.002746",
         r"calib_cam_to_cam.txt: P_rect_02\[:, :3\]: K's focal lengths must be positive, got fx=-721.5"),
        ("P_rect_02", "P_rect_02: 1443 0 1219 89.7 0 1443 345.7 0.4328 0 0 2 0.005492",
         r"calib_cam_to_cam.txt: P_rect_02\[:, :3\]: K must be \[\[fx, s, cx\], \[0, fy, cy\], \[0, 0, 1\]\]"),
    ],
)
def test_bad_cam_to_cam(
    kitti_sample_root: Path, tmp_path: Path, key: str, line: str | None, message: str
) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    edit_calib(folder.parent / "calib_cam_to_cam.txt", key, line)
    with pytest.raises(DataError, match=message):
        KittiRawDrive(tmp_path, DATE, DRIVE)


def test_bad_velo_to_cam(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    edit_calib(folder.parent / "calib_velo_to_cam.txt", "T", None)
    with pytest.raises(DataError, match=r"calib_velo_to_cam.txt: missing key 'T'"):
        KittiRawDrive(tmp_path, DATE, DRIVE)
    edit_calib(folder.parent / "calib_velo_to_cam.txt", "R", "R: 1 0 0 0 1 0 0 0 -1")
    edit_calib(folder.parent / "calib_velo_to_cam.txt", "T", "T: 0 0 0")
    # regression: a mirrored axis read "not a proper rotation (|R R^T - I| = 0.00e+00)", a rounding error's look
    with pytest.raises(
        DataError, match=r"calib_velo_to_cam.txt: R, T: rotation part is a reflection \(det = -1.0000\): one axis is "
                         r"mirrored"
    ):
        KittiRawDrive(tmp_path, DATE, DRIVE)


def test_missing_velodyne_folder(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    shutil.rmtree(folder / "velodyne_points")
    with pytest.raises(DataError, match=r"velodyne_points/data: missing folder"):
        KittiRawDrive(tmp_path, DATE, DRIVE)


def test_mismatched_counts_name_both_folders(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path, n_frames=3)
    (folder / "velodyne_points/data/0000000001.bin").unlink()
    with pytest.raises(DataError) as err:
        KittiRawDrive(tmp_path, DATE, DRIVE)
    message = str(err.value)
    assert str(folder / "image_02/data") in message and str(folder / "velodyne_points/data") in message
    assert "has 3 files" in message and "has 2" in message and "only in image_02/data/: 0000000001" in message


def test_a_drive_that_lost_a_few_scans_reads_the_frames_with_both_regression(kitti_sample_root: Path,
                                                                              tmp_path: Path) -> None:
    """KITTI raw drives that lost scans (2011_09_26 drive 0009, in the paper's training split) stopped the whole fit
    at setup: "images and scans do not pair up"."""
    folder = make_drive(kitti_sample_root, tmp_path, n_frames=10)
    (folder / "velodyne_points/data/0000000004.bin").unlink()
    with pytest.warns(UserWarning, match=r"_sync: 1 frame\(s\) of image_02/data/ have no file in "
                                         r"velodyne_points/data/ .*e\.g\. 0000000004\); the 9 frames with both"):
        drive = KittiRawDrive(tmp_path, DATE, DRIVE)
    assert len(drive) == 9 and f"{DATE}_drive_{DRIVE}/0000000004" not in drive.frame_ids


def test_bin_size_not_multiple_of_16(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    scan = folder / "velodyne_points/data/0000000001.bin"
    replace_file(scan, scan.read_bytes()[:-6])
    source = KittiRawDrive(tmp_path, DATE, DRIVE)
    source[0]  # the intact frame still loads
    with pytest.raises(DataError, match=rf"{scan}: size \d+ bytes is not a multiple of 16"):
        source[1]


def test_nan_and_inf_points_dropped_with_warning(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    scan = folder / "velodyne_points/data/0000000000.bin"
    points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
    bad = points.copy()
    bad[[3, 50, 700], 0] = np.nan
    bad[9, 2] = np.inf
    bad[11, 3] = -np.inf
    bad[12, 3] = np.nan
    replace_file(scan, bad.tobytes())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        frame = KittiRawDrive(tmp_path, DATE, DRIVE)[0]
    assert [str(w.message) for w in caught] == [
        f"{scan}: dropped 4 of {len(points)} points with NaN/inf coordinates",
        # regression: a point whose reflectance alone is not finite was dropped (all of a scan without reflectance,
        # "empty scan (no finite points)")
        f"{scan}: the reflectance of 2 of {len(points) - 4} points is NaN/inf, read as 0"]
    expected = points.copy()
    expected[[11, 12], 3] = 0.0
    np.testing.assert_array_equal(frame.points, np.delete(expected, [3, 9, 50, 700], axis=0))


def assert_scan_refused(root: Path, scan: Path, data: bytes, message: str) -> None:
    """Frame 0 of the drive under ``root``, its scan replaced by ``data``, is a DataError naming the scan."""
    replace_file(scan, data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DataError, match=rf"{scan}: {message}"):
            KittiRawDrive(root, DATE, DRIVE)[0]


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((0, 4), np.float32), "empty scan"),
        (np.full((5, 4), np.nan, np.float32), "empty scan"),
        (np.array([[-10.0, 0.0, 0.0, 0.5], [-3.0, 1.0, 0.0, 0.1]], np.float32), "no point lies in front"),
    ],
)
def test_unusable_scan(kitti_sample_root: Path, tmp_path: Path, points: np.ndarray, message: str) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    assert_scan_refused(tmp_path, folder / "velodyne_points/data/0000000000.bin", points.tobytes(), message)


def test_image_size_differs_from_calib(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    image = folder / "image_02/data/0000000000.png"
    small = np.asarray(Image.open(image))[:374]
    image.unlink()
    Image.fromarray(small).save(image)
    with pytest.raises(
        DataError, match=rf"{image}: image is 374x1242 .*calib_cam_to_cam.txt \(S_rect_02\) says 375x1242"
    ):
        KittiRawDrive(tmp_path, DATE, DRIVE)[0]


def test_unreadable_image(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    image = folder / "image_02/data/0000000001.png"
    replace_file(image, b"not a png at all")
    with pytest.raises(DataError, match=rf"{image}: unreadable image"):
        KittiRawDrive(tmp_path, DATE, DRIVE)[1]
    truncated = folder / "image_02/data/0000000000.png"
    replace_file(truncated, truncated.read_bytes()[:5000])
    with pytest.raises(DataError, match=rf"{truncated}: unreadable image"):
        KittiRawDrive(tmp_path, DATE, DRIVE)[0]


def test_16_bit_grey_image_is_not_read_as_white_regression(kitti_sample_root: Path, tmp_path: Path) -> None:
    """convert("RGB") clipped every 16-bit value above 255: a grey 16-bit PNG became an all-white frame."""
    folder = make_drive(kitti_sample_root, tmp_path)
    image = folder / "image_02/data/0000000000.png"
    grey = np.asarray(Image.open(image).convert("L"))
    image.unlink()
    Image.fromarray(grey.astype(np.uint16) * 257).save(image)
    assert Image.open(image).mode == "I;16"
    loaded = KittiRawDrive(tmp_path, DATE, DRIVE)[0].image
    assert loaded.dtype == np.uint8 and loaded.shape == (*grey.shape, 3)
    np.testing.assert_array_equal(loaded, np.repeat(grey[..., None], 3, axis=2))


def test_12_bit_data_in_a_16_bit_image_warns_and_8_bit_values_in_mode_i_are_kept(
        kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    image = folder / "image_02/data/0000000000.png"
    grey = np.asarray(Image.open(image).convert("L"))
    image.unlink()
    Image.fromarray(grey.astype(np.uint16) * 16).save(image)  # 12-bit values
    with pytest.warns(UserWarning, match=rf"{image}: 16-bit image whose values stay below 4096"):
        KittiRawDrive(tmp_path, DATE, DRIVE)[0]
    # regression: a colour one (PIL reads it as "RGB", by its top 8 bits) read almost black without a word
    colour = np.asarray(Image.open(folder / "image_02/data/0000000001.png").convert("RGB"))
    cv2.imwrite(str(image), colour[..., ::-1].astype(np.uint16) * 16)
    with pytest.warns(UserWarning, match=rf"{image}: 16-bit image whose values stay below 4096"):
        assert KittiRawDrive(tmp_path, DATE, DRIVE)[0].image.max() < 16
    cv2.imwrite(str(image), colour[..., ::-1].astype(np.uint16) * 257)  # full 16 bits: read as the 8-bit image
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(KittiRawDrive(tmp_path, DATE, DRIVE)[0].image, colour)
    # older Pillow reads 16-bit PNGs as 32-bit "I"; one holding 8-bit values keeps them (this Pillow cannot
    # write such a PNG, so the conversion is called directly)
    np.testing.assert_array_equal(_grey_to_rgb8(grey.astype(np.int32), "I", image)[..., 2], grey)
    np.testing.assert_array_equal(_grey_to_rgb8(grey.astype(np.int32) * 257, "I", image)[..., 0], grey)


def test_dot_files_are_not_frames(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    for sub, suffix in (("image_02", ".png"), ("velodyne_points", ".bin")):
        (folder / sub / "data" / f"._0000000000{suffix}").write_bytes(b"\0\5\26\7 AppleDouble")
    assert len(KittiRawDrive(tmp_path, DATE, DRIVE)) == 2


def test_unreadable_scan_is_a_data_error(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    scan = folder / "velodyne_points/data/0000000001.bin"
    scan.unlink()
    scan.mkdir()  # a folder where the scan should be: IsADirectoryError from numpy before
    with pytest.raises(DataError, match=rf"{scan}: cannot read point file"):
        KittiRawDrive(tmp_path, DATE, DRIVE)[1]


def test_crop_larger_than_image(kitti_sample_root: Path) -> None:
    with pytest.raises(DataError, match=r"calib_cam_to_cam.txt \(S_rect_02\): crop 376x1242 .* larger than"):
        KittiRawDrive(kitti_sample_root, DATE, DRIVE, crop=(376, 1242))


def test_bad_camera_value(kitti_sample_root: Path) -> None:
    with pytest.raises(ValueError, match="camera"):
        KittiRawDrive(kitti_sample_root, DATE, DRIVE, camera=4)


# --- writing a calibration back -------------------------------------------------------------------


def perturbed(T: np.ndarray) -> np.ndarray:
    c, s = np.cos(0.02), np.sin(0.02)
    phi = np.array([[c, -s, 0, 0.05], [s, c, 0, -0.03], [0, 0, 1, 0.02], [0, 0, 0, 1.0]])
    return T @ phi


def test_write_velo_to_cam_round_trip(kitti_sample_root: Path, tmp_path: Path, drive: KittiRawDrive) -> None:
    """Writing the rectified T back as the unrectified [R|T] and reloading gives the same T_cam_velo."""
    copy = make_drive(kitti_sample_root, tmp_path / "copy")
    target = copy.parent / "calib_velo_to_cam.txt"
    np.testing.assert_allclose(
        drive.velo_to_cam_from_rectified(drive.T_cam_velo), drive.T_velo_to_cam, atol=1e-12
    )
    T_new = perturbed(drive.T_cam_velo)
    drive.write_calibration(T_new, target)
    assert [p.name for p in target.parent.iterdir() if p.name.endswith(".tmp")] == []
    parsed = parse_calib_text(target)
    assert set(parsed) >= {"R", "T"} and parsed["R"].size == 9
    reloaded = KittiRawDrive(tmp_path / "copy", DATE, DRIVE)
    np.testing.assert_allclose(reloaded.T_cam_velo, T_new, rtol=0, atol=1e-10)


def test_write_refuses_non_rigid_and_keeps_old_file(tmp_path: Path) -> None:
    target = tmp_path / "calib_velo_to_cam.txt"
    write_velo_to_cam(target, np.eye(4))
    before = target.read_bytes()
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(DataError, match="rotation part is not a proper rotation"):
        write_velo_to_cam(target, bad)
    assert target.read_bytes() == before and len(list(tmp_path.iterdir())) == 1


# --- odometry layout ------------------------------------------------------------------------------


def make_odometry(kitti_sample_root: Path, root: Path, n_frames: int = 2) -> Path:
    """sequences/00 built from the sample: P0..P3 = P_rect_0i, Tr = R_rect_00·[R|T] (as KITTI odometry)."""
    date_dir = kitti_sample_root / DATE
    cam = parse_calib_text(date_dir / "calib_cam_to_cam.txt")
    velo = parse_calib_text(date_dir / "calib_velo_to_cam.txt")
    R_rect = cam["R_rect_00"].reshape(3, 3)
    Tr = np.hstack([R_rect @ velo["R"].reshape(3, 3), (R_rect @ velo["T"])[:, None]])
    seq = root / "sequences" / "00"
    (seq / "image_2").mkdir(parents=True)
    (seq / "velodyne").mkdir()
    lines = [f"P{i}: " + " ".join(repr(float(v)) for v in cam[f"P_rect_0{i}"]) for i in range(4)]
    lines.append("Tr: " + " ".join(repr(float(v)) for v in Tr.ravel()))
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    src = date_dir / f"{DATE}_drive_{DRIVE}_sync"
    for i in range(n_frames):
        (seq / "image_2" / f"{i:06d}.png").symlink_to(src / "image_02/data" / f"{i:010d}.png")
        (seq / "velodyne" / f"{i:06d}.bin").symlink_to(src / "velodyne_points/data" / f"{i:010d}.bin")
    return seq


def test_odometry_same_convention_as_raw(
    kitti_sample_root: Path, tmp_path: Path, drive: KittiRawDrive
) -> None:
    seq = make_odometry(kitti_sample_root, tmp_path)
    odo = KittiOdometrySequence(tmp_path, 0)
    assert isinstance(odo, FrameSource) and odo.name == "odometry_00" and len(odo) == 2
    # Independent: K = P2[:, :3], T = [I | K^-1 p4] · Tr from the text file.
    calib = parse_calib_text(seq / "calib.txt")
    P2 = calib["P2"].reshape(3, 4)
    Tr = np.vstack([calib["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    offset = np.eye(4)
    offset[:3, 3] = np.linalg.solve(P2[:, :3], P2[:, 3])
    np.testing.assert_allclose(odo.K, P2[:, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(odo.T_cam_velo, offset @ Tr, rtol=0, atol=1e-12)
    np.testing.assert_allclose(odo.T_cam_velo, drive.T_cam_velo, rtol=0, atol=1e-12)
    assert odo.image_size == (375, 1242)
    frame = odo[1]
    assert frame.frame_id == "odometry_00/000001" and frame.points.shape[1] == 4
    np.testing.assert_array_equal(frame.points, drive[1].points)
    same = KittiOdometrySequence.from_folder(seq)
    np.testing.assert_array_equal(same.T_cam_velo, odo.T_cam_velo)


def test_odometry_write_round_trip(kitti_sample_root: Path, tmp_path: Path) -> None:
    seq = make_odometry(kitti_sample_root, tmp_path)
    odo = KittiOdometrySequence(tmp_path, "00")
    T_new = perturbed(odo.T_cam_velo)
    odo.write_calibration(T_new, seq / "calib.txt")
    reloaded = KittiOdometrySequence(tmp_path, "00")
    np.testing.assert_allclose(reloaded.T_cam_velo, T_new, rtol=0, atol=1e-10)
    np.testing.assert_allclose(reloaded.K, odo.K, rtol=0, atol=0)
    assert set(reloaded.projections) == {"P0", "P1", "P2", "P3"}
    with pytest.raises(DataError, match="Tr: expected a 4x4"):
        write_odometry_calib(seq / "calib.txt", odo.projections, np.eye(3))


def test_an_odometry_field_of_view_error_names_calib_txt_regression(kitti_sample_root: Path,
                                                                     tmp_path: Path) -> None:
    """A P2 with a focal length in millimetres was refused as 'odometry_00: K's fx = 4 px ...', naming neither
    calib.txt nor P2, where the K came from."""
    seq = make_odometry(kitti_sample_root, tmp_path)
    edit_calib(seq / "calib.txt", "P2", "P2: 4 0 609.6 44.86 0 721.5 172.9 0.2164 0 0 1 0.002746")
    # 2·atan(621 / 4) = 179.3°: beyond the 170° of any pinhole camera
    with pytest.raises(DataError, match=r"odometry_00: K's fx = 4 px \(.*calib\.txt, P2\) gives the 1242-px image a "
                                        r"field of view of 179\.3°"):
        KittiOdometrySequence(tmp_path, 0)


def test_odometry_bad_input(kitti_sample_root: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"sequences/07: missing folder"):
        KittiOdometrySequence(tmp_path, 7)
    seq = make_odometry(kitti_sample_root, tmp_path, n_frames=3)
    edit_calib(seq / "calib.txt", "Tr", None)
    with pytest.raises(DataError, match=r"calib.txt: missing key 'Tr'"):
        KittiOdometrySequence(tmp_path, 0)
    edit_calib(seq / "calib.txt", "Tr", "Tr: 1 0 0 0 0 1 0 0 0 0 1 0")
    good_p2 = next(line for line in (seq / "calib.txt").read_text().splitlines() if line.startswith("P2:"))
    edit_calib(seq / "calib.txt", "P2", "P2: 721.5 0 609.6 44.86 0 -721.5 172.9 0.2164 0 0 1 0.002746")
    with pytest.raises(DataError, match=r"calib.txt: P2\[:, :3\]: K's focal lengths must be positive"):
        KittiOdometrySequence(tmp_path, 0)
    edit_calib(seq / "calib.txt", "P2", good_p2)
    # No size in calib.txt: every image must match the first one.
    image = seq / "image_2/000002.png"
    image.unlink()
    Image.fromarray(np.zeros((370, 1226, 3), np.uint8)).save(image)
    odo = KittiOdometrySequence(tmp_path, 0)
    with pytest.raises(
        DataError, match=rf"{image}: image is 370x1226 .* first image .*000000.png says 375x1242"
    ):
        odo[2]


def test_source_pickles_for_dataloader_workers(drive: KittiRawDrive) -> None:
    """Workers receive the source by pickling: small (no frame data), calibration unchanged."""
    import pickle

    blob = pickle.dumps(drive)
    assert len(blob) < 20_000
    copy = pickle.loads(blob)
    np.testing.assert_array_equal(copy.T_cam_velo, drive.T_cam_velo)
    np.testing.assert_array_equal(copy[3].points, drive[3].points)


@pytest.mark.parametrize(
    ("layout", "message"),
    [
        ("float64", r"% of the points lie beyond 10000 m; expected float32 metres"),
        ("xyz", r"% of the points have a negative reflectance; a KITTI .bin holds float32 x, y, z"),
        ("millimetres", r"% of the points lie beyond 10000 m"),
        ("centimetres", r"m from the LiDAR; expected metres \(is the scan in centimetres\?\)"),
    ],
)
def test_bin_in_another_layout_is_refused_not_calibrated_on_regression(
    kitti_sample_root: Path, tmp_path: Path, layout: str, message: str
) -> None:
    # all three pass the 16-byte size check; they were read as ~100k points of nonsense and calibrated on
    folder = make_drive(kitti_sample_root, tmp_path)
    scan = folder / "velodyne_points/data/0000000000.bin"
    points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
    data = {"float64": points.astype(np.float64),
            "xyz": points[: len(points) // 4 * 4, :3],
            "millimetres": points * np.float32([1000, 1000, 1000, 1]),
            "centimetres": points * np.float32([100, 100, 100, 1])}[layout]
    prefix = "the median point lies " if layout == "centimetres" else ""
    assert_scan_refused(tmp_path, scan, data.tobytes(), rf"{prefix}\d+ {message}")


def test_a_few_stray_values_do_not_refuse_a_real_scan(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    scan = folder / "velodyne_points/data/0000000000.bin"
    points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4).copy()
    points[:10, 3] = -1.0
    points[10:20, 0] = 1e6
    replace_file(scan, points.tobytes())
    assert len(KittiRawDrive(tmp_path, DATE, DRIVE)[0].points) == len(points)


def test_a_repeated_calibration_key_is_refused_not_last_one_wins_regression(
    kitti_sample_root: Path, tmp_path: Path
) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    velo = folder.parent / "calib_velo_to_cam.txt"
    velo.write_text(velo.read_text() + "T: 10 10 10\n")
    with pytest.raises(DataError, match=rf"{velo}: key\(s\) 'T' appear more than once"):
        KittiRawDrive(tmp_path, DATE, DRIVE)


def test_principal_point_outside_the_image_is_refused(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    edit_calib(folder.parent / "calib_cam_to_cam.txt", "P_rect_02",
               "P_rect_02: 721.5 0 50000 44.86 0 721.5 172.9 0.2164 0 0 1 0.002746")
    with pytest.raises(DataError, match=r"principal point \(cx, cy\) = \(50000, 172.9\) lies outside the 375x1242"):
        KittiRawDrive(tmp_path, DATE, DRIVE)


def test_an_interrupted_synthetic_drive_is_refused_regression(tiny_synthetic_root: Path, tmp_path: Path) -> None:
    # `regnet synth` killed after 3 of 40 frames: `regnet check` said ok and training read the 3 frames
    shutil.copytree(tiny_synthetic_root / DATE, tmp_path / DATE)
    folder = sorted((tmp_path / DATE).glob("*_sync"))[0]
    KittiRawDrive.from_folder(folder)
    manifest = folder / "synthetic.json"
    data = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**data, "complete": False}))
    with pytest.raises(DataError, match=rf"{folder}: `regnet synth` did not finish this drive \(synthetic.json "
                                        r"says complete: false\); run the same regnet synth command again"):
        KittiRawDrive.from_folder(folder)


def test_an_image_header_over_pillows_pixel_limit_is_a_data_error(kitti_sample_root: Path, tmp_path: Path) -> None:
    folder = make_drive(kitti_sample_root, tmp_path)
    image = folder / "image_02/data/0000000000.png"
    # a valid PNG header claiming 30000×30000 pixels: PIL raises DecompressionBombError, not an OSError
    png = bytearray(image.read_bytes())
    png[16:24] = (30000).to_bytes(4, "big") * 2
    png[29:33] = zlib.crc32(bytes(png[12:29])).to_bytes(4, "big")  # the IHDR chunk's CRC
    replace_file(image, bytes(png))
    with pytest.raises(DataError, match=rf"{image}: unreadable image"):
        image_header_size(image)


def test_a_slice_of_a_source_says_frames_are_read_one_at_a_time(drive: KittiRawDrive) -> None:
    # regression: source[0:2] was "'<=' not supported between instances of 'int' and 'slice'"
    with pytest.raises(TypeError, match=r"frames are read one at a time \(source\[i\]\), got slice"):
        drive[0:2]


# --- gaps found by mutation testing ---------------------------------------------------------------


def test_a_calibration_key_with_too_many_values_is_refused(kitti_sample_root: Path, tmp_path: Path) -> None:
    # 13 values (a pasted-on extra) must be named, not fail in reshape(3, 4) as a bare ValueError
    folder = make_drive(kitti_sample_root, tmp_path)
    edit_calib(folder.parent / "calib_cam_to_cam.txt", "P_rect_02",
               "P_rect_02: 721.5 0 609.6 44.86 0 721.5 172.9 0.2164 0 0 1 0.002746 7")
    with pytest.raises(DataError, match=r"calib_cam_to_cam.txt: key 'P_rect_02' has 13 values, expected 12"):
        KittiRawDrive(tmp_path, DATE, DRIVE)


@pytest.mark.parametrize("values", ["1242.5 375", "1242 0", "-1242 375"])
def test_an_image_size_that_is_not_whole_positive_pixels_is_refused(kitti_sample_root: Path, tmp_path: Path,
                                                                   values: str) -> None:
    # 1242.5 would be truncated to 1242 without a word; 0 must be named as S_rect's fault, not the camera's
    folder = make_drive(kitti_sample_root, tmp_path)
    edit_calib(folder.parent / "calib_cam_to_cam.txt", "S_rect_02", f"S_rect_02: {values}")
    with pytest.raises(DataError, match=r"calib_cam_to_cam.txt: S_rect_02 = \[.*\] is not a size"):
        KittiRawDrive(tmp_path, DATE, DRIVE)


@pytest.mark.parametrize("manifest", [{}, {"complete": "true"}, {"complete": 1}, []])
def test_a_synthetic_manifest_that_does_not_say_complete_true_is_refused(tiny_synthetic_root: Path, tmp_path: Path,
                                                                         manifest: object) -> None:
    # only `complete: true` is a finished drive (regnet synth writes true or false); anything else is refused
    shutil.copytree(tiny_synthetic_root / DATE, tmp_path / DATE)
    folder = sorted((tmp_path / DATE).glob("*_sync"))[0]
    (folder / "synthetic.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match=r"synthetic.json"):
        KittiRawDrive.from_folder(folder)


def test_an_odometry_sequence_outside_a_sequences_folder_is_refused(kitti_sample_root: Path, tmp_path: Path) -> None:
    # from_folder rebuilds <root>/sequences/<NN>: a copy in scratch/ would silently read the original's frames
    seq = make_odometry(kitti_sample_root, tmp_path)
    stray = tmp_path / "scratch" / seq.name
    shutil.copytree(seq, stray, symlinks=True)
    with pytest.raises(DataError, match=rf"{stray}: a KITTI odometry sequence must sit in a 'sequences' folder"):
        KittiOdometrySequence.from_folder(stray)


@pytest.mark.parametrize("write", [
    lambda path: write_velo_to_cam(path, np.eye(4)),
    lambda path: write_odometry_calib(path, {"P0": np.hstack([np.eye(3), np.zeros((3, 1))])}, np.eye(4)),
])
def test_a_calibration_write_that_fails_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                           write) -> None:
    # the calibration files are written by a rename: a write that fails midway leaves the old file whole
    target = tmp_path / "calib.txt"
    target.write_text("old\n")

    def full_disk(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("regnet_pl.data.files.os.fsync", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write(target)
    assert target.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["calib.txt"]
