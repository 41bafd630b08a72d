"""Oracles for the own-rig reader, layout detection and `regnet check` that mutation testing found missing.

Most use a tiny synthetic rig (48x64 images, a handful of points placed by hand) so that every count and pixel is
known without running the projection: T_cam_velo is KITTI's axis permutation (camera z = LiDAR x, x = -y, y = -z)
with no translation, so a LiDAR point (d, -x, -y) lands at camera (x, y, d) exactly.
"""

from __future__ import annotations

import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from regnet_pl.data.distortion import Distortion
from regnet_pl.data.frame import DataError
from regnet_pl.data.kitti import KittiRawDrive
from regnet_pl.data.rig import (
    CheckReport,
    OwnRigFolder,
    _print_some,
    attitude_problem,
    camera_attitude_deg,
    check_folder,
    check_not_source,
    detect_layout,
    ground_truth_warnings,
    inspect_folder,
    main,
    mounting_problem,
    open_source,
    overlay_frames,
    read_rig_calib,
    recordings_in,
    write_check_overlays,
    write_rig_calib,
)

SIZE = (48, 64)  # (height, width): not square, so a swap shows
K_SMALL = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
T_AXES = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
DATE = "2011_09_26"


def points_at_pixels(n: int, depth: float = 10.0) -> np.ndarray:
    """``n`` LiDAR points (N×3 float32) that land on distinct pixels of the SIZE image at ``depth`` metres."""
    rows, cols = np.divmod(np.arange(n), SIZE[1])
    assert n <= SIZE[0] * SIZE[1]
    # camera (x, y, z) = ((u - cx) z / f, (v - cy) z / f, z): the pixel centre, floor(u + 0.5) = u
    x = (cols - K_SMALL[0, 2]) * depth / K_SMALL[0, 0]
    y = (rows - K_SMALL[1, 2]) * depth / K_SMALL[1, 1]
    return np.stack([np.full(n, depth), -x, -y], axis=1).astype(np.float32)


def behind(n: int) -> np.ndarray:
    """``n`` LiDAR points behind the camera (none in view)."""
    return np.column_stack([np.full(n, -10.0), np.linspace(-1, 1, n), np.zeros(n)]).astype(np.float32)


def small_rig(
    root: Path, scans: list[np.ndarray], distortion: Distortion | None = None, T: np.ndarray = T_AXES
) -> Path:
    """An own-rig folder with one grey-ramp PNG and one .npy scan per entry of ``scans``."""
    (root / "images").mkdir(parents=True)
    (root / "points").mkdir()
    ramp = np.tile(np.arange(SIZE[1], dtype=np.uint8)[None, :, None] * 4, (SIZE[0], 1, 3))
    for i, scan in enumerate(scans):
        Image.fromarray(ramp).save(root / "images" / f"{i:06d}.png")
        np.save(root / "points" / f"{i:06d}.npy", scan)
    write_rig_calib(root / "calib.yaml", K_SMALL, T, SIZE, distortion)
    return root


def write_calib(path: Path, **changes: object) -> Path:
    """A calib.yaml of the small rig with ``changes`` (None deletes a key)."""
    data = {"K": K_SMALL.tolist(), "T_cam_velo": T_AXES.tolist(), "image_size": list(SIZE)}
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def drive(kitti_sample_root: Path) -> KittiRawDrive:
    return KittiRawDrive(kitti_sample_root, DATE, "unknown")


# --- calib.yaml -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "size",
    [
        [48, 64, 3],  # an image shape with channels
        [0, 64],
        [48, -64],
        [True, 64],  # YAML's true is no pixel count
        48,  # not a list: refused as one, not a TypeError
        "48x64",
    ],
)
def test_image_size_must_be_two_positive_integers(tmp_path: Path, size: object) -> None:
    path = write_calib(tmp_path / "calib.yaml", image_size=size)
    message = f"{path}: image_size must be [height, width] in pixels (two positive integers), got {size!r}"
    with pytest.raises(DataError, match=f"^{re.escape(message)}$"):
        read_rig_calib(path)


def test_image_size_is_height_then_width(tmp_path: Path) -> None:
    calib = read_rig_calib(write_calib(tmp_path / "calib.yaml"))
    assert calib.image_size == (48, 64)
    np.testing.assert_array_equal(calib.K, K_SMALL)
    np.testing.assert_array_equal(calib.T_cam_velo, T_AXES)  # LiDAR → camera as written, not inverted
    assert calib.T_cam_velo.dtype == np.float64


def test_a_ragged_t_cam_velo_is_named(tmp_path: Path) -> None:
    ragged = [[0, -1, 0, 0], [0, 0, -1], [1, 0, 0, 0], [0, 0, 0, 1]]
    path = write_calib(tmp_path / "calib.yaml", T_cam_velo=ragged)
    with pytest.raises(
        DataError,
        match=rf"{path}: T_cam_velo must be a 4x4 matrix of numbers, four rows of four; "
        r"got \[\[0, -1, 0, 0\], \[0, 0, -1\]",
    ):
        read_rig_calib(path)


def test_a_calib_json_or_folder_is_named(tmp_path: Path) -> None:
    (tmp_path / "calib.json").write_text("{}")
    with pytest.raises(
        DataError,
        match=r"calib.yaml: missing calibration file \(calib.json is there: rename it "
        r"calib.yaml\)$",
    ):
        read_rig_calib(tmp_path / "calib.yaml")
    (tmp_path / "calib.json").unlink()
    (tmp_path / "calib.yaml").mkdir()  # a folder by that name is no file
    with pytest.raises(DataError, match=r"calib.yaml: missing calibration file$"):
        read_rig_calib(tmp_path / "calib.yaml")


@pytest.mark.parametrize("text", ["- 1\n- 2\n", "just text\n", "42\n"])
def test_a_calib_yaml_that_is_not_a_mapping_is_named(tmp_path: Path, text: str) -> None:
    path = tmp_path / "calib.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=rf"{path}: expected a mapping with keys K, T_cam_velo, image_size$"):
        read_rig_calib(path)


@pytest.mark.parametrize(
    ("key", "hinted"),
    [("dist_coeffs", True), ("Distortion", True), ("k1", True), ("D", True), ("note", False)],
)
def test_an_unknown_distortion_key_gets_the_distortion_hint(tmp_path: Path, key: str, hinted: bool) -> None:
    path = write_calib(tmp_path / "calib.yaml", **{key: [0.1, 0.0, 0.0, 0.0]})
    with pytest.raises(DataError, match=rf"unknown key\(s\) '{key}'") as err:
        read_rig_calib(path)
    assert ("Write the lens distortion as distortion: [k1, k2, p1, p2, k3]" in str(err.value)) is hinted


def test_the_distortion_model_is_written_and_read_back(tmp_path: Path) -> None:
    lens = Distortion("equidistant", (0.1, -0.02, 0.003, -0.0004))
    calib = read_rig_calib(write_rig_calib(tmp_path / "calib.yaml", K_SMALL, T_AXES, SIZE, lens))
    assert calib.distortion == lens
    # four coefficients without a model are plumb_bob's k1, k2, p1, p2
    path = write_calib(tmp_path / "other.yaml", distortion=[0.1, -0.02, 0.003, -0.0004])
    assert read_rig_calib(path).distortion == Distortion("plumb_bob", lens.coefficients)


def test_write_rig_calib_refuses_a_bad_k_without_writing(tmp_path: Path) -> None:
    K = K_SMALL.copy()
    K[0, 0] = -50.0
    with pytest.raises(DataError, match="K's focal lengths must be positive"):
        write_rig_calib(tmp_path / "calib.yaml", K, T_AXES, SIZE)
    with pytest.raises(DataError, match=r"image_size: image_size must be \[height, width\]"):
        write_rig_calib(tmp_path / "calib.yaml", K_SMALL, T_AXES, (48, 0))
    assert list(tmp_path.iterdir()) == []


# --- the own-rig folder -----------------------------------------------------------------------------


def test_the_frames_of_a_small_rig_are_its_files(tmp_path: Path) -> None:
    scans = [points_at_pixels(7), points_at_pixels(9)]
    source = small_rig(tmp_path / "rig", scans)
    rig = OwnRigFolder(source)
    assert rig.image_size == SIZE and rig[0].image.shape == (*SIZE, 3)
    for i, scan in enumerate(scans):
        np.testing.assert_array_equal(rig[i].points[:, :3], scan)
        np.testing.assert_array_equal(rig[i].K, K_SMALL)
        np.testing.assert_array_equal(rig[i].T_cam_velo, T_AXES)
    assert rig.camera_frame == "the camera of calib.yaml, its images as they are (calib.yaml states no distortion)"


def test_a_rig_opened_as_dot_is_named_for_its_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    small_rig(tmp_path / "my_rig", [points_at_pixels(3)])
    monkeypatch.chdir(tmp_path / "my_rig")
    rig = OwnRigFolder(".")
    assert rig.name == "my_rig" and rig.frame_ids == ["my_rig/000000"]
    assert detect_layout(".") == "own_rig"


def test_a_distorted_rig_undistorts_and_writes_its_distortion(tmp_path: Path) -> None:
    lens = Distortion("plumb_bob", (-0.3, 0.1, 0.0, 0.0, 0.0))
    rig = OwnRigFolder(small_rig(tmp_path / "rig", [points_at_pixels(3)], lens))
    assert rig.camera_frame == "the camera of calib.yaml, its images undistorted with calib.yaml's distortion"
    raw = np.asarray(Image.open(tmp_path / "rig" / "images" / "000000.png"))
    assert rig.undistort is not None and not np.array_equal(rig[0].image, raw)
    T = T_AXES.copy()
    T[0, 3] = 0.02
    assert read_rig_calib(rig.write_calibration(T, tmp_path / "out.yaml")).distortion == lens


def test_stems_that_share_none_get_the_pair_hint_and_others_do_not(tmp_path: Path) -> None:
    rig = small_rig(tmp_path / "rig", [points_at_pixels(3)] * 2)
    (rig / "points" / "000001.npy").rename(rig / "points" / "000005.npy")  # one stem still in common
    with pytest.raises(DataError) as err:
        OwnRigFolder(rig)
    assert "regnet pair" not in str(err.value)
    (rig / "points" / "000000.npy").rename(rig / "points" / "000006.npy")  # none in common: time stamps?
    with pytest.raises(DataError, match=rf"; files named by their time stamps pair with `regnet pair {rig}`"):
        OwnRigFolder(rig)


def test_unpadded_frame_numbers_warn_at_the_second_frame_regression(tmp_path: Path) -> None:
    # the first step back can be the second stem: "10" before "2"
    rig = small_rig(tmp_path / "rig", [points_at_pixels(3)] * 2)
    for folder, suffix in (("images", ".png"), ("points", ".npy")):
        (rig / folder / f"000000{suffix}").rename(rig / folder / f"2{suffix}")
        (rig / folder / f"000001{suffix}").rename(rig / folder / f"10{suffix}")
    with pytest.warns(UserWarning, match=r"frames are ordered by file stem as strings, and 10 comes before 2"):
        assert OwnRigFolder(rig).frame_ids == ["rig/10", "rig/2"]


# --- layout detection -------------------------------------------------------------------------------


def _touch(folder: Path, *names: str) -> Path:
    folder.mkdir(parents=True)
    for name in names:
        if name.endswith("/"):
            (folder / name).mkdir()
        else:
            (folder / name).write_text("x\n")
    return folder


@pytest.mark.parametrize(
    ("names", "kind"),
    [
        (["calib.yaml"], "own_rig"),  # then OwnRigFolder names the missing images/
        (["images/"], "own_rig"),
        (["points/"], "own_rig"),
        (["calib.yaml", "calib.txt", "points/"], "own_rig"),  # a calib.txt of the user's beside
        (["velodyne/"], "kitti_odometry"),  # then the sequence names its missing calib.txt
        (["calib.txt"], "kitti_odometry"),
        # a sequence with a calib.yaml (and images/) of the user's is still the sequence
        (["calib.txt", "velodyne/", "image_2/", "calib.yaml", "images/"], "kitti_odometry"),
    ],
)
def test_each_layout_is_known_by_its_files(tmp_path: Path, names: list[str], kind: str) -> None:
    assert detect_layout(_touch(tmp_path / "rec", *names)) == kind


def test_images_beside_velodyne_is_an_own_rig_with_misplaced_scans(tmp_path: Path) -> None:
    folder = _touch(tmp_path / "rec", "images/", "velodyne/")
    with pytest.raises(
        DataError,
        match=rf"{folder}: an own-rig folder \(calib.yaml or images/\) with its scans in "
        r"velodyne/: an own rig keeps them in points/",
    ):
        detect_layout(folder)


def test_a_raw_drive_opened_as_dot_is_a_drive(drive: KittiRawDrive, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(drive.folder)
    assert detect_layout(".") == "kitti_raw"


def test_a_date_folder_without_drives_says_none(tmp_path: Path) -> None:
    folder = _touch(tmp_path / DATE, "calib_cam_to_cam.txt")
    with pytest.raises(DataError, match=r"a KITTI raw date folder; pass one drive folder in it: none$"):
        detect_layout(folder)


def test_recordings_in_lists_drives_sequences_and_rigs(tmp_path: Path) -> None:
    _touch(tmp_path / "2011_09_26_drive_0001_sync")
    _touch(tmp_path / "03", "calib.txt")
    _touch(tmp_path / "my_rig", "calib.yaml")
    _touch(tmp_path / "notes", "readme.txt")
    _touch(tmp_path / "2011_09_30", "calib_cam_to_cam.txt")
    _touch(tmp_path / "2011_09_30" / "2011_09_30_drive_0028_sync")
    assert recordings_in(tmp_path) == [
        "03",
        "2011_09_26_drive_0001_sync",
        "my_rig",
        "2011_09_30/2011_09_30_drive_0028_sync",
    ]


@pytest.mark.parametrize(("count", "listed"), [(5, "r0, r1, r2, r3, r4$"), (6, r"r0, r1, r2, r3, r4, …$")])
def test_unknown_layout_names_at_most_five_recordings(tmp_path: Path, count: int, listed: str) -> None:
    for i in range(count):
        _touch(tmp_path / "parent" / f"r{i}", "calib.yaml")
    with pytest.raises(DataError, match=rf"unknown layout; .*; it holds recording folders: pass one of {listed}"):
        detect_layout(tmp_path / "parent")


# --- open_source, the input files -------------------------------------------------------------------


@pytest.fixture
def sample_with_camera_3(tmp_path: Path, kitti_sample_root: Path) -> Path:
    """The sample drive with its image_02 also as image_03 (the sample's cam_to_cam has camera 3)."""
    shutil.copytree(kitti_sample_root, tmp_path / "raw", symlinks=True)
    folder = tmp_path / "raw" / DATE / f"{DATE}_drive_unknown_sync"
    (folder / "image_03").symlink_to(folder / "image_02", target_is_directory=True)
    return folder


def test_open_source_passes_camera_and_crop(sample_with_camera_3: Path, tmp_path: Path) -> None:
    opened = open_source(sample_with_camera_3, camera=3)
    assert isinstance(opened, KittiRawDrive) and opened.camera == 3
    assert "P_rect_03" in opened.camera_frame
    report = inspect_folder(sample_with_camera_3, camera=3, max_frames=1)
    assert report.source.camera == 3
    rig = small_rig(tmp_path / "rig", [points_at_pixels(3)])
    assert open_source(rig, crop=(40, 56)).image_size == (40, 56)


def test_check_not_source_refuses_a_drives_calibration_file_and_folder(drive: KittiRawDrive, tmp_path: Path) -> None:
    # the calibration files of a KITTI drive lie outside its folder, in the date folder
    with pytest.raises(ValueError, match=r"--out .*calib_velo_to_cam.txt: is the input file"):
        check_not_source(drive.velo_to_cam_file, "--out", [drive])
    with pytest.raises(ValueError, match=r"--out .*: lies in the input folder"):
        check_not_source(drive.folder / "estimate.yaml", "--out", [drive])
    check_not_source(tmp_path / "estimate.yaml", "--out", [drive])


# --- the camera's attitude and mounting -------------------------------------------------------------


def camera_axes(tilt_deg: float, roll_deg: float) -> np.ndarray:
    """Columns: the image's x, y axes and the optical axis, in a frame with x forward and z up, of a camera
    looking forward tilted ``tilt_deg`` up and rolled ``roll_deg`` (> 0: the image's x axis below the horizon)."""
    t, r = math.radians(tilt_deg), math.radians(roll_deg)
    optical = np.array([math.cos(t), 0.0, math.sin(t)])
    right = np.array([0.0, -1.0, 0.0])
    down = np.cross(optical, right)  # the image's y axis before the roll: (sin t, 0, -cos t)
    x = math.cos(r) * right + math.sin(r) * down
    y = -math.sin(r) * right + math.cos(r) * down
    return np.column_stack([x, y, optical])


@pytest.mark.parametrize("tilt", [-80.0, -35.0, 0.0, 12.5, 59.0, 85.0])
@pytest.mark.parametrize("roll", [-170.0, -44.0, 0.0, 30.0, 91.0, 179.0])
def test_camera_attitude_is_tilt_and_roll(tilt: float, roll: float) -> None:
    R = camera_axes(tilt, roll)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(camera_attitude_deg(R), (tilt, roll), atol=1e-9)


def test_a_camera_straight_up_past_rounding_is_90_degrees() -> None:
    R = camera_axes(90.0, 0.0)
    R[2, 2] = 1.0 + 2e-16  # an arcsin of 1 + ε is NaN
    assert camera_attitude_deg(R)[0] == 90.0


@pytest.mark.parametrize(
    ("tilt", "roll", "message"),
    [
        (55.0, 0.0, None),
        (-55.0, 40.0, None),
        (0.0, -40.0, None),
        (65.0, 0.0, "T_cam_velo points the camera 65° up with X (at most 60° for a street to be in view)"),
        (-70.0, 0.0, "T_cam_velo points the camera 70° down with X (at most 60° for a street to be in view)"),
        (0.0, 48.0, "T_cam_velo rolls the camera 48° about its optical axis with X (at most 45°; 180° is upside down)"),
        (
            0.0,
            -50.0,
            "T_cam_velo rolls the camera 50° about its optical axis with X (at most 45°; 180° is upside down)",
        ),
        (
            10.0,
            180.0,
            "T_cam_velo rolls the camera 180° about its optical axis with X (at most 45°; 180° is upside down)",
        ),
    ],
)
def test_attitude_limits(tilt: float, roll: float, message: str | None) -> None:
    assert attitude_problem(camera_axes(tilt, roll), "X") == message


@pytest.mark.parametrize(
    ("t", "distance"),
    [([3.0, 4.0, 0.0], None), ([0.0, 0.0, -5.0], None), ([3.0, 4.0, 0.01], 5.00001), ([6.0, 0.0, 0.0], 6.0)],
)
def test_mounting_limit_is_five_metres_inclusive(t: list[float], distance: float | None) -> None:
    T = T_AXES.copy()
    T[:3, 3] = t
    problem = mounting_problem(T)
    if distance is None:
        assert problem is None
    else:
        assert problem.startswith(f"T_cam_velo puts the camera {distance:.2f} m from the LiDAR, expected at most 5 m")


def test_ground_truth_warnings_name_the_drives_velo_to_cam_once(kitti_sample_with_T) -> None:
    def cm(T: np.ndarray) -> np.ndarray:
        T = T.copy()
        T[:3, 3] *= 100
        return T

    folder = kitti_sample_with_T(cm)
    source = open_source(folder)
    said: set[Path] = set()
    first = ground_truth_warnings(source, folder, said)
    assert len(first) == 1 and first[0].startswith(f"{source.velo_to_cam_file}: T_cam_velo puts the camera ")
    assert first[0].endswith(f"; `regnet check {folder}` lists it")
    assert said == {source.velo_to_cam_file}
    assert ground_truth_warnings(source, folder, said) == []
    assert len(ground_truth_warnings(source, folder)) == 1  # without said: each time
    problems = check_folder(folder)
    assert problems[0].startswith(f"{source.velo_to_cam_file}: T_cam_velo puts the camera ")


def test_ground_truth_warnings_of_the_attitude_alone(tmp_path: Path) -> None:
    T = np.eye(4)  # the camera's optical axis is the LiDAR's z: straight up
    rig = OwnRigFolder(small_rig(tmp_path / "rig", [points_at_pixels(3)], T=T))
    warnings_ = ground_truth_warnings(rig, "RIG")
    assert warnings_ == [
        f"{rig.calib_file}: T_cam_velo points the camera 90° up with the LiDAR upright (at most 60° "
        "for a street to be in view): is T_cam_velo LiDAR → camera, in metres, into the camera's "
        "optical frame (z forward, x right, y down)? `regnet check RIG --overlays DIR` shows it"
    ]


# --- regnet check -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("n", "sparse"), [(500, False), (499, True)])
def test_a_frame_needs_500_points_in_view(tmp_path: Path, n: int, sparse: bool) -> None:
    rig = small_rig(tmp_path / "rig", [np.concatenate([points_at_pixels(n), behind(300)]), points_at_pixels(600)])
    report = inspect_folder(rig)
    assert report.in_view == {0: ("rig/000000", n), 1: ("rig/000001", 600)}
    assert report.problems == []
    if sparse:
        assert report.warnings == [
            "rig: 1 of 2 frames (rig/000000) have fewer than 500 LiDAR points in the image "
            "under T_cam_velo (at most 499, 1 m or further); regnet calibrate and monitor "
            "leave them out"
        ]
    else:
        assert report.warnings == []


def test_points_nearer_than_one_metre_are_not_counted(tmp_path: Path) -> None:
    scan = np.concatenate([points_at_pixels(40, depth=0.75), points_at_pixels(30, depth=1.0)])
    report = inspect_folder(small_rig(tmp_path / "rig", [scan]))
    assert report.in_view == {0: ("rig/000000", 30)}


def test_the_sparse_frames_are_named_by_their_largest_count(tmp_path: Path) -> None:
    rig = small_rig(tmp_path / "rig", [points_at_pixels(100), points_at_pixels(200), points_at_pixels(50)])
    (problem,) = inspect_folder(rig).problems
    assert problem.startswith(
        "rig: 3 of 3 frames (rig/000000, rig/000001, rig/000002) have fewer than 500 LiDAR "
        "points in the image under T_cam_velo (at most 200, 1 m or further)"
    )


def test_max_frames_past_the_end_checks_every_frame(tmp_path: Path) -> None:
    rig = small_rig(tmp_path / "rig", [points_at_pixels(600)] * 2)
    report = inspect_folder(rig, max_frames=10)
    assert report.frames_checked == 2 and sorted(report.in_view) == [0, 1] and report.problems == []


def test_a_truncated_scan_past_max_frames_is_named_once(tmp_path: Path) -> None:
    rig = small_rig(tmp_path / "rig", [points_at_pixels(600)] * 3)
    (rig / "points" / "000002.npy").unlink()
    (rig / "points" / "000002.bin").write_bytes(b"\0" * 20)
    (problem,) = inspect_folder(rig, max_frames=1).problems
    assert "000002.bin: size 20 bytes is not a multiple of 16" in problem
    problems = inspect_folder(rig).problems
    assert len(problems) == 1 and "000002.bin" in problems[0]


def test_overlay_frames_round_to_the_nearest_loaded_frame() -> None:
    report = CheckReport(Path("x"), in_view={i: (f"x/{i}", 1000) for i in (0, 1, 2, 5, 9)})
    # positions 0, 4/3, 8/3, 4 of the five loaded frames
    assert overlay_frames(report, 4) == [0, 1, 5, 9]
    assert overlay_frames(report, 2) == [0, 9]
    assert overlay_frames(report, 0) == [] and overlay_frames(report, -1) == []


def test_overlays_label_the_count_and_the_undistortion(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from regnet_pl import plots

    drawn: list[tuple] = []

    def draw(image, points, K, stages, labels, path, min_depth):  # noqa: ANN001, ANN202
        drawn.append((points, K, stages, labels, path, min_depth))
        return path

    monkeypatch.setattr(plots, "draw_overlays", draw)
    lens = Distortion("plumb_bob", (-0.1, 0.0, 0.0, 0.0))
    rig = small_rig(tmp_path / "rig", [points_at_pixels(510), points_at_pixels(520)], lens)
    report = inspect_folder(rig)
    assert write_check_overlays(report, tmp_path / "out", 3) == [
        tmp_path / "out" / "rig_000000.png",
        tmp_path / "out" / "rig_000001.png",
    ]
    assert [d[3] for d in drawn] == [
        ["calib.yaml: 510 points in view (undistorted)"],
        ["calib.yaml: 520 points in view (undistorted)"],
    ]
    np.testing.assert_array_equal(drawn[0][2][0], T_AXES)
    assert drawn[0][5] == 1.0


def test_check_draws_three_overlays_by_default(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = small_rig(tmp_path / "rig", [points_at_pixels(600)] * 4)
    assert main([str(rig), "--overlays", str(tmp_path / "out")]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "rig_000000.png",
        "rig_000002.png",
        "rig_000003.png",
    ]
    assert "image size: 48x64 (height x width)" in capsys.readouterr().out


@pytest.mark.parametrize(("count", "more"), [(20, None), (21, "  ... and 1 more"), (25, "  ... and 5 more")])
def test_print_some_lists_twenty(capsys: pytest.CaptureFixture[str], count: int, more: str | None) -> None:
    _print_some("problems", [f"p{i}" for i in range(count)])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"problems ({count}):" and lines[1:21] == [f"  - p{i}" for i in range(20)]
    assert lines[21:] == ([] if more is None else [more])


def test_the_note_counts_the_files_frames_csv_leaves_out(tmp_path: Path) -> None:
    # 2 of 3 frames listed: 4 files listed, 2 left out (test_pairing's folder has 6 of each, which hid a swap)
    rig = small_rig(tmp_path / "rig", [points_at_pixels(600)] * 3)
    (rig / "frames.csv").write_text("image,points\n000000.png,000000.npy\n000001.png,000001.npy\n")
    report = inspect_folder(rig)
    assert report.notes == [
        f"2 files in images/ and points/ are not in frames.csv (e.g. 000002.png); `regnet pair "
        f"{rig} --force` pairs again"
    ]


@pytest.mark.parametrize("size", [(48.9, 64), (True, 64), ("48", "64"), 48])
def test_write_rig_calib_refuses_an_image_size_it_would_truncate_regression(tmp_path: Path, size: object) -> None:
    # int() wrote (48.9, 64) as [48, 64], True as 1 and "48" as 48: a calib.yaml other than the one asked for, from
    # values read_rig_calib refuses
    with pytest.raises(DataError, match=r"calib.yaml: image_size: image_size must be \[height, width\] in pixels"):
        write_rig_calib(tmp_path / "calib.yaml", K_SMALL, T_AXES, size)
    assert list(tmp_path.iterdir()) == []
    # NumPy's integers (an image's shape) are integers
    path = write_rig_calib(tmp_path / "calib.yaml", K_SMALL, T_AXES, np.array([48, 64], dtype=np.int64))
    assert read_rig_calib(path).image_size == (48, 64) and "image_size: [48, 64]\n" in path.read_text()
    path = write_rig_calib(tmp_path / "calib.yaml", K_SMALL, T_AXES, (np.uint16(48), np.int32(64)))
    assert read_rig_calib(path).image_size == (48, 64)
