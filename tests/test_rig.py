"""Own-rig folders built from the real sample, layout detection, `regnet check`."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from regnet_pl.cli import main as regnet_main
from regnet_pl.data.frame import DataError, FrameSource
from regnet_pl.data.kitti import KittiOdometrySequence, KittiRawDrive
from regnet_pl.data.rig import (
    OwnRigFolder,
    check_folder,
    detect_layout,
    inspect_folder,
    main,
    open_source,
    read_rig_calib,
    write_rig_calib,
)
from regnet_pl.data.splits import load_split, load_split_folders, split_root

DATE, DRIVE = "2011_09_26", "unknown"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def drive(kitti_sample_root: Path) -> KittiRawDrive:
    return KittiRawDrive(kitti_sample_root, DATE, DRIVE)


def make_rig(drive: KittiRawDrive, root: Path) -> Path:
    """3 frames: frame 0 as .bin, 1 as N×4 float32 .npy, 2 as N×3 float64 .npy; calib from the drive."""
    (root / "images").mkdir(parents=True)
    (root / "points").mkdir()
    for i in range(3):
        (root / "images" / f"{i:06d}.png").symlink_to(drive.image_files[i])
    shutil.copy(drive.point_files[0], root / "points" / "000000.bin")
    np.save(root / "points" / "000001.npy", drive[1].points)
    np.save(root / "points" / "000002.npy", drive[2].points[:, :3].astype(np.float64))
    write_rig_calib(root / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size)
    return root


@pytest.fixture
def rig(drive: KittiRawDrive, tmp_path: Path) -> Path:
    return make_rig(drive, tmp_path / "my_rig")


def test_rig_frames_match_the_kitti_frames(rig: Path, drive: KittiRawDrive) -> None:
    source = OwnRigFolder(rig)
    assert isinstance(source, FrameSource) and len(source) == 3 and source.name == "my_rig"
    np.testing.assert_array_equal(source.K, drive.K)
    np.testing.assert_array_equal(source.T_cam_velo, drive.T_cam_velo)
    assert source.image_size == (375, 1242)
    for i in range(3):
        ours, ref = source[i], drive[i]
        assert ours.frame_id == f"my_rig/{i:06d}" and ours.points.dtype == np.float32
        np.testing.assert_array_equal(ours.image, ref.image)
        if i < 2:
            np.testing.assert_array_equal(ours.points, ref.points)
    xyz_only = source[2].points
    np.testing.assert_array_equal(xyz_only[:, :3], drive[2].points[:, :3])
    assert (xyz_only[:, 3] == 0).all()


def test_calib_yaml_round_trips_exactly(tmp_path: Path, drive: KittiRawDrive) -> None:
    path = write_rig_calib(tmp_path / "calib.yaml", drive.K, drive.T_cam_velo, (375, 1242))
    K, T, size, distortion = read_rig_calib(path)
    assert distortion is None
    np.testing.assert_array_equal(K, drive.K)
    np.testing.assert_array_equal(T, drive.T_cam_velo)
    assert size == (375, 1242)
    data = yaml.safe_load(path.read_text())  # plain YAML any tool can read
    assert np.asarray(data["T_cam_velo"]).shape == (4, 4) and data["image_size"] == [375, 1242]
    assert [p.name for p in tmp_path.iterdir()] == ["calib.yaml"]


def test_rig_write_calibration_keeps_uncropped_K(rig: Path, drive: KittiRawDrive, tmp_path: Path) -> None:
    source = OwnRigFolder(rig, crop=(352, 1216))
    assert source.image_size == (352, 1216) and source[0].image.shape == (352, 1216, 3)
    T_new = drive.T_cam_velo.copy()
    T_new[:3, 3] += [0.01, -0.02, 0.03]
    out = source.write_calibration(T_new, tmp_path / "out" / "calib.yaml")
    K, T, size, _ = read_rig_calib(out)
    np.testing.assert_array_equal(K, drive.K)
    np.testing.assert_array_equal(T, T_new)
    assert size == (375, 1242)


def rewrite_calib(rig: Path, **changes: object) -> None:
    data = yaml.safe_load((rig / "calib.yaml").read_text())
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    (rig / "calib.yaml").write_text(yaml.safe_dump(data))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"K": None}, "missing key 'K'"),
        ({"image_size": None}, "missing key 'image_size'"),
        ({"K": [[700, 0, 600], [0, 700, 180]]}, "K must be a finite 3x3 matrix"),
        # regression: a NaN in K was said as "got shape (3, 3)", the shape expected
        ({"K": [[float("nan"), 0, 600], [0, 700, 180], [0, 0, 1]]}, r"K must be a finite 3x3 matrix, got \[\[nan, "),
        ({"K": [[700, 0, 600], [0, 700, 180], [0, 0, 2]]}, r"K must be \[\[fx, s, cx\]"),
        ({"K": [[-700, 0, 600], [0, 700, 180], [0, 0, 1]]}, "K's focal lengths must be positive"),
        # regression: a ragged row leaked NumPy's "inhomogeneous shape after 1 dimensions"
        ({"K": [[700, 0, 600], [0, 700], [0, 0, 1]]}, r"K must be a 3x3 matrix of numbers, three rows of three; got "
                                                      r"\[\[700, 0, 600\], \[0, 700\], \[0, 0, 1\]\]$"),
        ({"T_cam_velo": np.eye(4)[:3].tolist()}, "T_cam_velo: expected a 4x4 transform"),
        ({"T_cam_velo": (2 * np.eye(4)).tolist()}, "T_cam_velo: last row must be 0 0 0 1"),
        (
            {"T_cam_velo": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()},
            "T_cam_velo: rotation part is a reflection",
        ),
        ({"image_size": [1242.0, 375]}, r"image_size must be \[height, width\]"),
        ({"image_size": [375]}, r"image_size must be \[height, width\]"),
        # regressions: read as numbers (True -> 1.0, "0.05" -> 0.05) or ignored without a word
        ({"K": [[700, 0, 600], [0, 700, 180], [0, 0, True]]}, "K: expected numbers, got True"),
        ({"T_cam_velo": [[1, 0, 0, "0.05"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
         "T_cam_velo: expected numbers, got '0.05'"),
        ({"D": [0.1, -0.2, 0, 0, 0]}, "unknown key\\(s\\) 'D'; a calib.yaml holds only K, T_cam_velo, "
         "image_size, distortion, distortion_model. Write the lens distortion as distortion: \\[k1, k2, p1, p2, k3\\]"),
        ({"distortion": [0.1, -0.2, 0, 0]}, None),
        ({"distortion": [0.1, -0.2, 0, 0, 0, 0]}, "the plumb_bob model takes 4 or 5 distortion coefficients, got 6"),
        ({"distortion": [0.1, -0.2, 0, 0], "distortion_model": "equidistant"}, None),
        ({"distortion": [0.1, -0.2, 0, 0, 0], "distortion_model": "equidistant"},
         "the equidistant model takes 4 distortion coefficients, got 5"),
        ({"distortion": [0.1] * 8, "distortion_model": "rational_polynomial"}, None),
        ({"distortion": [0.1, -0.2, 0, 0], "distortion_model": "fisheye"},
         r"distortion_model must be one of plumb_bob, rational_polynomial, equidistant, got 'fisheye' \(OpenCV's "
         r"fisheye model is equidistant\)"),
        ({"distortion": [0.1, "-0.2", 0, 0]}, "distortion must be a list of finite numbers"),
        ({"distortion": [0.1, float("nan"), 0, 0]}, "distortion must be a list of finite numbers"),
        ({"distortion": 0.1}, "distortion must be a list of finite numbers"),
        # regressions: a 400-digit integer ended in NumPy's OverflowError traceback
        ({"K": [[700, 0, 10**400], [0, 700, 180], [0, 0, 1]]}, "K: the integer 100000000000… \\(401 digits\\) is "
                                                              "too large for a number"),
        ({"distortion": [10**400, 0, 0, 0]}, "distortion must be a list of finite numbers"),
        ({"distortion_model": "plumb_bob"}, "distortion_model without distortion coefficients"),
        ({"T_cam_lidar": np.eye(4).tolist()}, "unknown key\\(s\\) 'T_cam_lidar'"),
        # a misspelt key is named with the one missing
        ({"T_cam_velo": None, "T_cam_lidar": np.eye(4).tolist()},
         "missing key 'T_cam_velo' \\(it has 'T_cam_lidar', which nothing reads\\)"),
    ],
)
def test_bad_calib_yaml(rig: Path, changes: dict, message: str | None) -> None:
    rewrite_calib(rig, **changes)
    if message is None:  # the good neighbours of the bad values
        assert OwnRigFolder(rig).distortion.coefficients == tuple(changes["distortion"])
        return
    with pytest.raises(DataError, match=rf"{rig / 'calib.yaml'}: {message}"):
        OwnRigFolder(rig)


def test_regression_a_t_cam_velo_appended_to_calib_yaml_replaced_the_first(rig: Path) -> None:
    calib = rig / "calib.yaml"
    calib.write_text(calib.read_text() + "T_cam_velo: [[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    with pytest.raises(DataError, match=rf"{calib}: key 'T_cam_velo' appears more than once in one mapping"):
        OwnRigFolder(rig)


def test_calib_not_yaml_or_missing(rig: Path) -> None:
    (rig / "calib.yaml").write_text("K: [1, 2\n  oops: [")
    with pytest.raises(DataError, match="calib.yaml: not valid YAML"):
        OwnRigFolder(rig)
    (rig / "calib.yaml").rename(rig / "calib.yml")
    with pytest.raises(DataError, match=r"calib.yaml: missing calibration file \(calib.yml is there: rename it "
                                        r"calib.yaml\)$"):
        OwnRigFolder(rig)
    (rig / "calib.yml").unlink()
    with pytest.raises(DataError, match="calib.yaml: missing calibration file$"):
        OwnRigFolder(rig)


def test_a_rotation_rounded_to_three_decimals_is_named_regression(rig: Path, drive: KittiRawDrive) -> None:
    """A T_cam_velo copied with 3 decimals was refused as "not a proper rotation (|R R^T - I| = 2.21e-04)", which does
    not say what to do; the message now names the rounding (and a matrix that is no rotation at all does not)."""
    rewrite_calib(rig, T_cam_velo=np.round(drive.T_cam_velo, 3).tolist())
    with pytest.raises(DataError, match=r"calib.yaml: T_cam_velo: rotation part is not a proper rotation "
                                        r"\(\|R R\^T - I\| = \d\.\d\de-0[34]\); its entries look rounded: write them "
                                        r"with 6 or more decimals \(the limit is 0.0001\)$"):
        OwnRigFolder(rig)
    rewrite_calib(rig, T_cam_velo=np.round(drive.T_cam_velo, 6).tolist())
    OwnRigFolder(rig)
    shear = np.eye(4)
    shear[0, 1] = 0.5
    rewrite_calib(rig, T_cam_velo=shear.tolist())
    with pytest.raises(DataError, match=r"not a proper rotation \(\|R R\^T - I\| = 5.00e-01\)$"):
        OwnRigFolder(rig)


def test_an_image_size_given_as_width_x_height_is_named(rig: Path) -> None:
    rewrite_calib(rig, image_size=[1242, 375])
    with pytest.raises(DataError, match=r"lies outside the 1242x375 \(height x width\) image that .*calib.yaml "
                                        r"\(image_size\) states: is the size given as width x height\?"):
        OwnRigFolder(rig)


def test_a_focal_length_in_millimetres_is_refused_regression(rig: Path, drive: KittiRawDrive) -> None:
    """fx = fy = 4 (mm) put the whole front half of the scan into a few pixels: regnet check said ok and calibrate
    gave an estimate."""
    K = drive.K.copy()
    K[0, 0] = K[1, 1] = 4.0
    rewrite_calib(rig, K=K.tolist())
    with pytest.raises(DataError, match=r"my_rig: K's fx = 4 px \(.*my_rig/calib\.yaml\) gives the 1242-px image a "
                                        r"field of view of 179.3°, more than a pinhole camera's 170°: is K in "
                                        r"millimetres\?"):
        OwnRigFolder(rig)


def test_a_field_of_view_error_names_the_calib_yaml_regression(rig: Path, drive: KittiRawDrive) -> None:
    """The error for a K in millimetres began with the folder's name alone ('my_rig: K's fx = 4 px ...'), the one
    check of calib.yaml's K whose message did not name the file to edit."""
    K = drive.K.copy()
    K[1, 1] = 3.0  # fy alone: 2·atan(187.5 / 3) = 178.2°
    rewrite_calib(rig, K=K.tolist())
    with pytest.raises(DataError) as err:
        OwnRigFolder(rig)
    assert f"({rig / 'calib.yaml'})" in str(err.value) and "K's fy = 3 px" in str(err.value)


def test_a_principal_point_far_from_the_centre_warns(rig: Path, drive: KittiRawDrive) -> None:
    """A K for another image size (or one with cx, cy swapped) puts every point off by much of the image; inside the
    image, nothing said so."""
    K = drive.K.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        OwnRigFolder(rig)  # KITTI's: 1 % from the centre
    K[1, 2] = 370.0  # inside the image, 49 % of its height below the centre
    rewrite_calib(rig, K=K.tolist())
    with pytest.warns(UserWarning, match=r"my_rig: K's principal point \(cx, cy\) = \(609.559, 370\) lies 49% of the "
                                         r"image's size from the centre of the 375x1242 .*calib.yaml \(image_size\) "
                                         r"states: is K for another image "
                                         r"size, or the size given as width x height\?"):
        OwnRigFolder(rig)


def test_the_k_of_the_half_size_stream_warns_regression(tmp_path: Path) -> None:
    # a centred 1280x720 camera's K halved (its 640x360 stream's) lies 24.96 % from the centre, under the quarter
    # that warned: `regnet check` said "ok" of a K that squeezes every point into the top-left quarter
    rig = tmp_path / "rig"
    for folder in ("images", "points"):
        (rig / folder).mkdir(parents=True)
    (rig / "images" / "000000.png").write_bytes(b"")
    (rig / "points" / "000000.bin").write_bytes(b"")
    K = np.array([[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]])
    write_rig_calib(rig / "calib.yaml", K, np.eye(4), (720, 1280))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        OwnRigFolder(rig)
    K[:2] /= 2
    write_rig_calib(rig / "calib.yaml", K, np.eye(4), (720, 1280))
    with pytest.warns(UserWarning, match=r"K's principal point \(cx, cy\) = \(319.75, 179.75\) lies 25% of the "
                                         r"image's size from the centre .*: is K for another image size"):
        OwnRigFolder(rig)


def test_rig_image_size_differs_from_calib(rig: Path) -> None:
    rewrite_calib(rig, image_size=[370, 1224])
    with pytest.raises(
        DataError, match=r"000000.png: image is 375x1242 .*calib.yaml \(image_size\) says 370x1224"
    ):
        OwnRigFolder(rig)[0]


def test_a_jpeg_with_an_exif_orientation_is_refused_regression(rig: Path) -> None:
    # regression: PIL read the stored pixels of a JPEG whose tag says "rotated 180°", which cv2.imread and
    # calibration tools turn upright: the image was silently upside down against the K such a tool gave
    from PIL import Image

    image = rig / "images" / "000000.png"
    with Image.open(image) as im:
        exif = Image.Exif()
        exif[0x0112] = 3
        im.convert("RGB").save(rig / "images" / "000000.jpg", exif=exif)
        exif[0x0112] = 1  # upright: read as before
        im.convert("RGB").save(rig / "images" / "000001.jpg", exif=exif)
    image.unlink()
    (rig / "images" / "000001.png").unlink()
    source = OwnRigFolder(rig)
    assert source[1].image.shape == (375, 1242, 3)
    with pytest.raises(DataError, match=r"000000.jpg: the image's EXIF orientation tag says rotated 180°"):
        source[0]


def test_rig_unpaired_stems_name_both_folders(rig: Path) -> None:
    (rig / "points" / "000001.npy").unlink()
    with pytest.raises(DataError) as err:
        OwnRigFolder(rig)
    assert f"{rig / 'images'} has 3 files, {rig / 'points'} has 2" in str(err.value)
    assert f"only in {rig.name}/images/: 000001" in str(err.value)
    # regression: images of a type it does not read were "0 files", as if the folder were empty
    for png in sorted((rig / "images").glob("*.png")):
        png.rename(png.with_suffix(".bmp"))
    with pytest.raises(DataError) as err:
        OwnRigFolder(rig)
    assert f"{rig / 'images'} has 0 files (and 3 of a type it does not read, e.g. 000000.bmp)" in str(err.value)


def test_rig_frame_numbers_not_zero_padded_are_warned_of_regression(tmp_path: Path) -> None:
    # stems 1, 10, 4 were frames in that order without a word (sorted as strings, as documented)
    rig = tmp_path / "rig"
    for folder in ("images", "points"):
        (rig / folder).mkdir(parents=True)
    for n in (1, 4, 10):
        (rig / "images" / f"frame_{n}.png").write_bytes(b"")
        (rig / "points" / f"frame_{n}.bin").write_bytes(b"")
    write_rig_calib(rig / "calib.yaml", np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.eye(4), (480, 640))
    with pytest.warns(UserWarning, match=r"images: frames are ordered by file stem as strings, and frame_10 comes "
                                         r"before frame_4: zero-pad the numbers \(regnet monitor, "):
        source = OwnRigFolder(rig)
    assert source.frame_ids == ["rig/frame_1", "rig/frame_10", "rig/frame_4"]  # the documented order, kept
    for n in (1, 4, 10):
        for folder, suffix in (("images", ".png"), ("points", ".bin")):
            (rig / folder / f"frame_{n}{suffix}").rename(rig / folder / f"frame_{n:03d}{suffix}")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert OwnRigFolder(rig).frame_ids == ["rig/frame_001", "rig/frame_004", "rig/frame_010"]


def test_rig_duplicate_stem(rig: Path) -> None:
    shutil.copy(rig / "points" / "000000.bin", rig / "points" / "000000.npy")
    with pytest.raises(DataError, match=r"points: two files for frame '000000'"):
        OwnRigFolder(rig)


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.zeros((10, 5), np.float32), r"points have shape \(10, 5\), expected N×3"),
        (np.zeros(12, np.float32), r"points have shape \(12,\)"),
        (np.ones((10, 3), np.int32), "points have dtype int32, expected float32/float64 metres"),
    ],
)
def test_rig_bad_npy(rig: Path, array: np.ndarray, message: str) -> None:
    np.save(rig / "points" / "000001.npy", array)
    with pytest.raises(DataError, match=rf"000001.npy: {message}"):
        OwnRigFolder(rig)[1]


def test_rig_npy_nan_and_garbage(rig: Path) -> None:
    points = np.load(rig / "points" / "000001.npy")
    points[:4, 1] = np.nan
    np.save(rig / "points" / "000001.npy", points)
    with pytest.warns(UserWarning, match=rf"000001.npy: dropped 4 of {len(points)} points"):
        assert len(OwnRigFolder(rig)[1].points) == len(points) - 4
    (rig / "points" / "000001.npy").write_bytes(b"garbage")
    # regression: numpy's own message said to load the file with allow_pickle
    with pytest.raises(DataError, match=r"000001.npy: not a .npy file \(no NumPy header\); save points with np.save"):
        OwnRigFolder(rig)[1]
    np.save(rig / "points" / "000001.npy", np.array([{"x": 1.0}], dtype=object))
    with pytest.raises(DataError, match="000001.npy: holds Python objects, not a float array of points$"):
        OwnRigFolder(rig)[1]


def test_missing_rig_folders(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="nowhere: missing folder"):
        OwnRigFolder(tmp_path / "nowhere")
    (tmp_path / "rig").mkdir()
    write_rig_calib(tmp_path / "rig" / "calib.yaml", np.eye(3), np.eye(4), (10, 10))
    with pytest.raises(DataError, match=r"rig/images: missing folder"):
        OwnRigFolder(tmp_path / "rig")


# --- layout detection, open_source, regnet check ---------------------------------------------------


def test_detect_and_open_each_layout(rig: Path, drive: KittiRawDrive, tmp_path: Path) -> None:
    assert detect_layout(rig) == "own_rig" and isinstance(open_source(rig), OwnRigFolder)
    assert detect_layout(drive.folder) == "kitti_raw"
    opened = open_source(drive.folder, crop=(370, 1224))
    assert isinstance(opened, KittiRawDrive) and opened.image_size == (370, 1224)
    seq = tmp_path / "odo" / "sequences" / "03"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "image_2").mkdir()
    (seq / "calib.txt").write_text(
        "P2: "
        + " ".join(map(str, np.hstack([drive.K, np.zeros((3, 1))]).ravel()))
        + "\nTr: 1 0 0 0 0 1 0 0 0 0 1 0\n"
    )
    for i in range(2):
        (seq / "image_2" / f"{i:06d}.png").symlink_to(drive.image_files[i])
        (seq / "velodyne" / f"{i:06d}.bin").symlink_to(drive.point_files[i])
    assert detect_layout(seq) == "kitti_odometry"
    odo = open_source(seq)
    assert isinstance(odo, KittiOdometrySequence) and len(odo) == 2 and odo.name == "odometry_03"
    assert open_source(seq, crop=(352, 1216)).image_size == (352, 1216)  # the crop reaches a sequence too
    # regression: a calib.txt of the user's beside calib.yaml, images/ and points/ made it "an odometry sequence
    # outside a sequences folder"
    (rig / "calib.txt").write_text("intrinsics from the vendor's sheet\n")
    assert detect_layout(rig) == "own_rig" and len(open_source(rig)) == 3


def test_detect_layout_explains(tmp_path: Path, kitti_sample_root: Path) -> None:
    with pytest.raises(
        DataError, match="a KITTI raw date folder; pass one drive folder in it: 2011_09_26_drive"
    ):
        detect_layout(kitti_sample_root / DATE)
    (tmp_path / "sequences").mkdir()
    with pytest.raises(DataError, match="a KITTI odometry root; pass one sequence folder"):
        detect_layout(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="empty: unknown layout; expected a KITTI raw drive folder"):
        detect_layout(tmp_path / "empty")
    # regressions (a README walkthrough): a rig's parent said only "unknown layout", and an own rig with its scans
    # in velodyne/ was taken for a KITTI odometry sequence outside a 'sequences' folder
    (tmp_path / "parent" / "my_rig").mkdir(parents=True)
    (tmp_path / "parent" / "my_rig" / "calib.yaml").write_text("x: 1\n")
    with pytest.raises(DataError, match=r"parent: unknown layout; .*; it holds recording folders: pass one of my_rig$"):
        detect_layout(tmp_path / "parent")
    # a KITTI raw root: its drives are one folder further down (the shared sample, regnet synth's --out)
    with pytest.raises(DataError, match=r"unknown layout; .*; it holds recording folders: pass one of "
                                        rf"{DATE}/{DATE}_drive_"):
        detect_layout(kitti_sample_root)
    (tmp_path / "parent" / "my_rig" / "velodyne").mkdir()
    with pytest.raises(DataError, match=r"my_rig: an own-rig folder \(calib.yaml or images/\) with its scans in "
                                        r"velodyne/: an own rig keeps them in points/"):
        detect_layout(tmp_path / "parent" / "my_rig")


def test_check_folder(rig: Path, drive: KittiRawDrive) -> None:
    assert check_folder(rig) == []
    assert check_folder(drive.folder) == []
    (rig / "points" / "000000.bin").write_bytes(b"\0" * 20)
    (rig / "images" / "000002.png").unlink()
    (rig / "images" / "000002.png").write_bytes(b"broken")
    problems = check_folder(rig)
    assert len(problems) == 2
    assert "000000.bin: size 20 bytes is not a multiple of 16" in problems[0]
    assert "000002.png: unreadable image" in problems[1]
    assert check_folder(rig.parent / "nope") == [f"{rig.parent / 'nope'}: missing folder"]


def test_check_main_ok(rig: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(rig)]) == 0
    out = capsys.readouterr().out
    assert "kind:       own_rig" in out and "frames:     3 (3 loaded)" in out
    assert "image size: 375x1242 (height x width)" in out and "721.5377" in out and "609.5593" in out
    assert "ok: no problems found" in out
    assert main([str(rig), "--crop", "352", "1216", "--max-frames", "1"]) == 0
    out = capsys.readouterr().out
    assert "352x1216 (height x width), cropped from 375x1242" in out and "(1 loaded)" in out
    assert "596.5593" in out  # cx shifted by the 13 px left margin


def test_check_main_problems(rig: Path, capsys: pytest.CaptureFixture[str]) -> None:
    points = np.load(rig / "points" / "000001.npy")
    points[0, 0] = np.inf
    np.save(rig / "points" / "000001.npy", points)
    rewrite_calib(rig, image_size=[370, 1224])
    assert main([str(rig)]) == 1
    out = capsys.readouterr().out
    assert "problems (3):" in out and "says 370x1224" in out
    assert main([str(rig), "--crop", "400", "1224"]) == 1
    assert "crop 400x1224 (height x width) is larger than the image, 370x1224" in capsys.readouterr().out
    rewrite_calib(rig, image_size=[375, 1242])
    assert main([str(rig)]) == 0  # a NaN/inf point is a warning, not a problem
    assert "warnings (1):" in capsys.readouterr().out


def test_check_via_regnet_cli(
    drive: KittiRawDrive, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert regnet_main(["check", str(drive.folder), "--max-frames", "2"]) == 0
    out = capsys.readouterr().out
    assert "kind:       kitti_raw" in out and "frames:     10 (2 loaded)" in out
    assert regnet_main(["check", str(tmp_path)]) == 1
    assert "unknown layout" in capsys.readouterr().out
    assert regnet_main(["check", str(drive.folder), "--camera", "7"]) == 2
    assert capsys.readouterr().err.startswith("regnet check: error: ")


def test_check_refuses_a_camera_index_for_an_own_rig_regression(rig: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`regnet check RIG --camera 7` checked the rig's one camera and said "ok" (exit 0) of a camera not there."""
    assert regnet_main(["check", str(rig), "--camera", "7", "--max-frames", "1"]) == 2
    assert (f"--camera 7: {rig} is an own-rig folder, which has one camera (--camera picks one of a KITTI drive's)"
            in capsys.readouterr().err)
    assert regnet_main(["check", str(rig), "--max-frames", "1"]) == 0


# --- the paper's split ----------------------------------------------------------------------------


def test_paper_split() -> None:
    path = REPO / "conf" / "splits" / "kitti_paper.yaml"
    split = load_split(path)
    assert split["val"] == [(DATE, "0005"), (DATE, "0070")]
    assert split["test"] == [("2011_09_30", "0028")]
    train = split["train"]
    assert len(train) == 43 and all(date == DATE for date, _ in train)
    assert (DATE, "0005") not in train and (DATE, "0070") not in train and (DATE, "0119") not in train
    assert [d for _, d in train][:3] == ["0001", "0002", "0009"] and train[-1] == (DATE, "0117")
    assert split_root(path) == Path("data/kitti_raw")
    folders = load_split_folders(path)
    assert folders["test"] == ["2011_09_30/2011_09_30_drive_0028_sync"] and len(folders["train"]) == 43


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("train: [{date: 2011_09_26, drives: ['0001']}]", "train\\[0\\].date: expected a quoted"),
        ("train: [{date: '2011_09_26', drives: [0070]}]", "drive 56 must be a quoted string"),
        (
            "train: [{date: '2011_09_26', drives: ['0001']}]\nval: [{date: '2011_09_26', drives: ['0001']}]",
            "val\\[0\\].drives: 2011_09_26 drive 0001 is already in train",
        ),
        ("tran: []", "unknown keys \\['tran'\\]"),
        ("train: [{date: '2011_09_26'}]", "expected \\{date: ..., drives: \\[...\\]\\}"),
        # each check on its own (found by mutation testing: these could go without a failing test)
        ("- train\n- val", "expected a mapping with keys root, train, val, test"),
        ("train: {date: '2011_09_26', drives: ['0001']}", "train must be a list of \\{date, drives\\} entries"),
        ("train: [{date: '2011_09_26', drives: ['0001'], drive: ['0002']}]", "train\\[0\\]: expected \\{date: "),
        ("train: [{date: '2011_09_26_', drives: ['0001']}]", "train\\[0\\].date: expected a quoted YYYY_MM_DD"),
        ("val: [{date: '2011_09_26', drives: []}]", "val\\[0\\].drives: expected a non-empty list"),
    ],
)
def test_bad_split_files(tmp_path: Path, text: str, message: str) -> None:
    """Regression: YAML reads unquoted 0070 as octal 56 and 2011_09_26 as 20110926; both must be refused."""
    path = tmp_path / "split.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_split(path)


def test_split_root_is_none_when_unnamed_and_must_be_a_path(tmp_path: Path) -> None:
    path = tmp_path / "split.yaml"
    path.write_text("train: [{date: '2011_09_26', drives: ['0001']}]\n")
    assert split_root(path) is None
    path.write_text("root: 5\ntrain: [{date: '2011_09_26', drives: ['0001']}]\n")
    with pytest.raises(ValueError, match=r"split.yaml: root must be a path string, got 5"):
        split_root(path)


def test_write_rig_calib_refuses_bad_values_without_writing(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="T_cam_velo: rotation part"):
        write_rig_calib(tmp_path / "calib.yaml", np.eye(3), np.diag([2.0, 1, 1, 1]), (10, 10))
    assert list(tmp_path.iterdir()) == []


def test_rig_grey_jpeg_becomes_rgb(rig: Path, drive: KittiRawDrive) -> None:
    from PIL import Image

    (rig / "images" / "000001.png").unlink()
    Image.open(drive.image_files[1]).convert("L").save(rig / "images" / "000001.JPG", quality=95)
    image = OwnRigFolder(rig)[1].image
    assert image.shape == (375, 1242, 3) and image.dtype == np.uint8 and image.flags.writeable
    assert (image[..., 0] == image[..., 1]).all() and (image[..., 1] == image[..., 2]).all()


def test_check_refuses_max_frames_below_one_regression(rig: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # --max-frames 0 loaded no frame and said "ok: no problems found"
    with pytest.raises(ValueError, match="--max-frames must be >= 1"):
        main([str(rig), "--max-frames", "0"])


def test_a_file_given_as_the_data_folder_is_named_a_file(rig: Path) -> None:
    with pytest.raises(DataError, match=rf"{rig / 'calib.yaml'}: a file; pass the folder of a recording"):
        detect_layout(rig / "calib.yaml")


def test_check_names_a_calibration_that_puts_no_points_in_the_image_regression(rig: Path, drive: KittiRawDrive) -> None:
    """A T_cam_velo in cm, or in the ROS body frame, passed `regnet check` and was refused by `regnet calibrate`
    (no usable frame, too_few_points) without naming the calibration (found by an own-rig walkthrough)."""
    T = drive.T_cam_velo.copy()
    T[:3, 3] *= 100  # cm
    write_rig_calib(rig / "calib.yaml", drive.K, T, drive.image_size)
    misplaced, problem = check_folder(rig)
    # regression: with ~700 points in view (a 720p rig) a T in cm passed, and calibrate wrote a 36 m translation
    distance = np.linalg.norm(T[:3, 3])
    assert misplaced == (f"{rig / 'calib.yaml'}: T_cam_velo puts the camera {distance:.2f} m from the LiDAR, expected "
                         "at most 5 m (KITTI's: 0.29 m): is its translation in cm or mm? The paper's widest expert "
                         "corrects 1.5 m")
    assert problem.startswith("my_rig: 3 of 3 frames (my_rig/000000, my_rig/000001, my_rig/000002) have fewer than "
                              "500 LiDAR points in the image under T_cam_velo")
    assert "is T_cam_velo LiDAR → camera, in metres, into the camera's optical frame" in problem
    write_rig_calib(rig / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size)
    np.save(rig / "points" / "000001.npy", drive[1].points[:100])  # one sparse scan: a warning
    report = inspect_folder(rig)
    assert report.problems == [] and len(report.warnings) == 1
    assert report.warnings[0].startswith("my_rig: 1 of 3 frames (my_rig/000001) have fewer than 500 LiDAR points")


def test_check_warns_of_an_inverted_T_cam_velo_regression(rig: Path, drive: KittiRawDrive) -> None:
    """T given camera → LiDAR passed `regnet check` ("ok": a 360° LiDAR puts thousands of points into the image
    under the inverse too), while `regnet synth --rig` refused the same file."""
    assert inspect_folder(rig).warnings == []
    write_rig_calib(rig / "calib.yaml", drive.K, np.linalg.inv(drive.T_cam_velo), drive.image_size)
    report = inspect_folder(rig)
    assert report.problems == []  # a camera may be mounted rotated on purpose: a warning
    assert report.warnings == [
        f"{rig / 'calib.yaml'}: T_cam_velo rolls the camera 90° about its optical axis with the LiDAR upright (at most "
        "45°; 180° is upside down): is T_cam_velo LiDAR → camera, in metres, into the camera's optical frame (z "
        "forward, x right, y down)? An inverted T_cam_velo still puts thousands of a 360° LiDAR's points into the "
        "image: look at the --overlays"]
    T_body = drive.T_cam_velo.copy()
    T_body[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]) @ T_body[:3, :3]  # x forward
    write_rig_calib(rig / "calib.yaml", drive.K, T_body, drive.image_size)
    assert "T_cam_velo points the camera 89° up with the LiDAR upright" in inspect_folder(rig).warnings[0]


# --- regnet check --overlays -------------------------------------------------------------------------


def _drawn_pixels(png: Path, image: np.ndarray) -> int:
    """Pixels of the overlay PNG that differ from the halved camera image (points and the label)."""
    import cv2

    overlay = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    plain = cv2.resize(image, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    assert overlay.shape == plain.shape
    return int((np.abs(overlay.astype(int) - plain).max(axis=2) > 40).sum())


def test_check_overlays_draw_the_folders_calibration(rig: Path, drive: KittiRawDrive, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "overlays"
    assert main([str(rig), "--overlays", str(out), "--overlay-frames", "2"]) == 0
    text = capsys.readouterr().out
    assert f"overlays:   {out}: my_rig_000000.png, my_rig_000002.png" in text  # first and last
    assert "in view:    median 16280 LiDAR points per frame in the image under T_cam_velo (min 16105, max 16313" in text
    assert sorted(p.name for p in out.iterdir()) == ["my_rig_000000.png", "my_rig_000002.png"]
    good = _drawn_pixels(out / "my_rig_000000.png", drive[0].image)
    # a T_cam_velo in cm leaves the image bare but for the label; the overlay is still drawn, for a look at why
    T = drive.T_cam_velo.copy()
    T[:3, 3] *= 100
    write_rig_calib(rig / "calib.yaml", drive.K, T, drive.image_size)
    assert main([str(rig), "--overlays", str(out), "--overlay-frames", "1"]) == 1
    bare = _drawn_pixels(out / "my_rig_000000.png", drive[0].image)
    assert bare < 8000 < good, (bare, good)  # the label box alone is ~6k pixels


def test_check_overlay_frames_spread_over_the_loaded_frames() -> None:
    from regnet_pl.data.rig import CheckReport, overlay_frames

    report = CheckReport(Path("x"), in_view={i: (f"x/{i}", 1000) for i in (0, 1, 2, 5, 9)})
    assert overlay_frames(report, 3) == [0, 2, 9]
    assert overlay_frames(report, 1) == [0]
    assert overlay_frames(report, 10) == [0, 1, 2, 5, 9]
    assert overlay_frames(CheckReport(Path("x")), 3) == []


def test_check_overlays_refuse_the_data_folder_and_a_file(rig: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("x")
    # one line each, without the usage block (regression: argparse's usage came first)
    for args, message in (
        (["--overlays", str(rig / "overlays")], "lies in the input folder"),
        (["--overlays", str(rig / "calib.yaml")], "lies in the input folder"),
        (["--overlays", str(tmp_path / "file")], "is a file, not a folder"),
        (["--overlays", str(tmp_path / "file" / "sub")], f"{tmp_path / 'file'} is a file, not a folder"),
        (["--overlays", str(tmp_path / "o"), "--overlay-frames", "0"], "--overlay-frames must be >= 1"),
        (["--overlay-frames", "2"], "--overlay-frames needs --overlays DIR"),
    ):
        assert regnet_main(["check", str(rig), *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("regnet check: error: --overlay") and message in err and err.count("\n") == 1
    assert not (rig / "overlays").exists() and not (tmp_path / "o").exists()


def test_check_does_not_count_a_frame_that_failed_to_load_as_loaded_regression(
        rig: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A frame whose image could not be read was counted: `frames: 3 (3 loaded)` above its own problem."""
    (rig / "images" / "000002.png").unlink()
    (rig / "images" / "000002.png").write_bytes(b"broken")
    assert main([str(rig)]) == 1
    out = capsys.readouterr().out
    assert "frames:     3 (3 checked, 2 loaded)" in out and "000002.png: unreadable image" in out
    assert main([str(rig), "--max-frames", "2"]) == 0
    assert "frames:     3 (2 loaded)" in capsys.readouterr().out
