"""`regnet pair`: own-rig images and scans named by time stamps, paired by time into frames.csv, which the folder
then reads; stamp formats; refusals."""

from __future__ import annotations

import shutil
import warnings
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest

from regnet_pl.cli import main as regnet_main
from regnet_pl.data.frame import DataError
from regnet_pl.data.kitti import KittiRawDrive
from regnet_pl.data.pairing import pair_by_time, pair_stamps, read_frames_csv, stamp_of
from regnet_pl.data.rig import OwnRigFolder, write_rig_calib
from regnet_pl.data.rig import main as check_main

T0 = 1317384506


def _rig(root: Path, images: list[str], scans: list[str]) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "points").mkdir()
    for name in images:
        (root / "images" / name).write_bytes(b"")
    for name in scans:
        (root / "points" / name).write_bytes(b"")
    return root


def _names(stamps: np.ndarray, suffix: str) -> list[str]:
    return [f"{T0 + s:.6f}{suffix}" for s in stamps]


def test_each_scan_gets_the_image_nearest_in_time(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    camera = np.arange(90) / 30 + rng.uniform(-0.002, 0.002, 90)  # 30 Hz, jittered
    lidar = np.arange(30) / 10 + 0.004  # 10 Hz, 4 ms after the camera's clock
    rig = _rig(tmp_path / "rig", _names(camera, ".png"), _names(lidar, ".bin"))
    frames = pair_by_time(rig, 0.05)
    assert [scan.name for _, scan, _ in frames] == _names(lidar, ".bin")  # every scan, in time order
    stamps = np.array([float(Decimal(n[:-4]) - T0) for n in _names(camera, ".png")])  # as named, to the µs
    for image, scan, offset in frames:
        assert offset == float(Decimal(image.stem) - Decimal(scan.stem))
        assert abs(offset) == pytest.approx(np.abs(stamps - float(Decimal(scan.stem) - T0)).min(), abs=1e-9)


def test_an_image_nearest_to_two_scans_goes_with_the_nearer_and_far_scans_are_left_out(tmp_path: Path) -> None:
    rig = _rig(tmp_path / "rig", _names(np.array([0.0, 1.0]), ".png"),
               _names(np.array([0.05, 0.02, 0.5, 1.04]), ".npy"))
    frames = pair_by_time(rig, 0.2)
    assert [(i.stem, s.stem) for i, s, _ in frames] == [(f"{T0:.6f}", f"{T0 + 0.02:.6f}"),
                                                      (f"{T0 + 1:.6f}", f"{T0 + 1.04:.6f}")]
    with pytest.raises(DataError, match=r"no scan has an image within 0.001 s \(the nearest pair is 0.020 s apart\)"):
        pair_by_time(rig, 0.001)


def test_scans_named_in_nanoseconds_read_as_seconds_are_named_regression(tmp_path: Path) -> None:
    # the message gave the pair as 1317384504682615552.000 s apart and asked about --stamps only
    scans = [f"{int((T0 + s) * 10**9)}.bin" for s in (0.0, 0.1)]
    rig = _rig(tmp_path / "rig", _names(np.array([0.0, 0.1]), ".png"), scans)
    with pytest.raises(DataError, match=r"the scans' stamps are ~10⁹ times the images': are they nanoseconds "
                                        r"\(--point-stamps nanoseconds\)\?$"):
        pair_by_time(rig, 0.05)
    assert len(pair_by_time(rig, 0.05, point_stamps="nanoseconds")) == 2


@pytest.mark.parametrize(("stem", "fmt", "seconds"), [
    ("1317384506.123456789", "seconds", "1317384506.123456789"),
    ("frame_1317384506.5", "seconds", "1317384506.5"),
    ("cam0-1317384506123456789", "nanoseconds", "1317384506.123456789"),
    ("1317384506.5", "sec.nsec", "1317384506.000000005"),  # ROS 2's pointcloud_to_pcd: nanoseconds unpadded
    ("000123", "seconds", "123"),
])
def test_time_stamps_in_file_names(stem: str, fmt: str, seconds: str) -> None:
    assert stamp_of(stem, fmt, Path("x")) == Decimal(seconds)


@pytest.mark.parametrize(("stem", "fmt", "message"), [
    ("left", "seconds", "ends in no time stamp"),
    ("1317384506.5", "nanoseconds", "is not a time stamp in nanoseconds"),
    ("1317384506", "sec.nsec", "is not a time stamp in sec.nsec"),
    ("1317384506.1234567890", "sec.nsec", "is not a time stamp in sec.nsec"),
    ("170000_002000000", "nanoseconds", "ends in two numbers"),  # six digits already make a number of seconds
])
def test_names_that_are_not_stamps_are_refused(stem: str, fmt: str, message: str) -> None:
    with pytest.raises(DataError, match=rf"images/{stem}.png: the file name '{stem}' {message}"):
        stamp_of(stem, fmt, Path(f"images/{stem}.png"))


@pytest.fixture(scope="module")
def drive(kitti_sample_root: Path) -> KittiRawDrive:
    return KittiRawDrive(kitti_sample_root, "2011_09_26", "unknown")


def test_pair_then_read_the_folder_as_the_drive(drive: KittiRawDrive, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    rig = tmp_path / "rig"
    (rig / "images").mkdir(parents=True)
    (rig / "points").mkdir()
    for i in range(3):  # a camera at 30 Hz beside a LiDAR at 10 Hz: images 0.1 s apart are the frames
        t = T0 + 0.1 * i
        shutil.copy(drive.point_files[i], rig / "points" / f"{t:.6f}.bin")
        for k, dt in enumerate((-0.031, 0.003, 0.036)):
            shutil.copy(drive.image_files[i if k == 1 else (i + 1) % 3], rig / "images" / f"{t + dt:.6f}.png")
    write_rig_calib(rig / "calib.yaml", drive.K, drive.T_cam_velo, drive.image_size)
    with pytest.raises(DataError, match=r"images and scans do not pair up: .*; files named by their time stamps "
                                        rf"pair with `regnet pair {rig}`"):
        OwnRigFolder(rig)
    assert regnet_main(["pair", str(rig)]) == 0
    assert "wrote" in (out := capsys.readouterr().out) and "3 frames of 3 scans and 9 images" in out
    assert "median 3.0 ms, max 3.0 ms" in out
    source = OwnRigFolder(rig)
    assert len(source) == 3 and source.frame_ids[0] == f"rig/{T0 + 0.003:.6f}"
    for i in range(3):
        np.testing.assert_array_equal(source[i].image, drive[i].image)
        np.testing.assert_array_equal(source[i].points, drive[i].points)
    assert check_main([str(rig)]) == 0
    out = capsys.readouterr().out
    assert "frames:     3 (3 loaded, listed in frames.csv)" in out
    assert "note:       6 files in images/ and points/ are not in frames.csv" in out  # the camera's other images
    assert regnet_main(["pair", str(rig)]) == 2
    assert "frames.csv: exists; pass --force to pair again" in capsys.readouterr().err
    assert regnet_main(["pair", str(rig), "--force", "--max-offset", "0.04"]) == 0


def test_bad_frames_files_are_refused_naming_the_line(tmp_path: Path) -> None:
    rig = _rig(tmp_path / "rig", ["a.png", "b.png"], ["a.bin"])
    csv = rig / "frames.csv"
    for text, message in [
        ("img,pts\na.png,a.bin\n", "the first line must be the header image,points"),
        ("image,points\na.png\n", r"line 2: expected an image and a points file name, got \['a.png'\]"),
        ("image,points\na.png,a.txt\n", r"line 2: a.txt is not a .bin, .npy, .pcd file"),
        ("image,points,offset_s\na.png,a.bin,0\n\na.png,a.bin,0\n", "line 4: a.png is listed twice"),
        ("image,points\n", "lists no frames"),
    ]:
        csv.write_text(text)
        with pytest.raises(DataError, match=rf"frames.csv: {message}"):
            read_frames_csv(csv, rig / "images", rig / "points")
    csv.write_text("image,points\nb.png,a.bin\n")
    assert read_frames_csv(csv, rig / "images", rig / "points") == [(rig / "images" / "b.png",
                                                                     rig / "points" / "a.bin")]


def test_frames_csv_rows_out_of_time_order_are_warned_of_regression(tmp_path: Path) -> None:
    # rows sorted by hand were read in their order without a word: regnet monitor streamed, and --max-frames took,
    # frames of other moments
    scans = _names(np.array([0.0, 0.1, 0.2]), ".bin")
    images = _names(np.array([0.004, 0.104, 0.204]), ".png")
    rig = _rig(tmp_path / "rig", images, scans)
    csv = rig / "frames.csv"
    order = [1, 0, 2]
    csv.write_text("image,points\n\n" + "".join(f"{images[k]},{scans[k]}\n" for k in order))
    with pytest.warns(UserWarning, match=rf"frames.csv: the rows are not in time order: line 4's points {scans[0]} "
                                         rf"is not later than line 3's {scans[1]}; regnet monitor, .*: sort the rows "
                                         r"by time, or pair again with `regnet pair .*rig --force`"):
        frames = read_frames_csv(csv, rig / "images", rig / "points")
    assert [s.name for _, s in frames] == [scans[k] for k in order]  # read as written: the warning only says so
    csv.write_text("image,points\n" + "".join(f"{i},{s}\n" for i, s in zip(images, scans, strict=True)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_frames_csv(csv, rig / "images", rig / "points")
        # ROS 2's unpadded sec.nsec names are in order as sec.nsec, names that are no numbers have no order to check
        ros2 = _rig(tmp_path / "ros2", ["a.png", "b.png", "c.png"], [f"{T0}.{n}.pcd" for n in (5, 60, 123456789)])
        (ros2 / "frames.csv").write_text("image,points\nc.png,1317384506.5.pcd\na.png,1317384506.60.pcd\n"
                                         "b.png,1317384506.123456789.pcd\n")
        assert len(read_frames_csv(ros2 / "frames.csv", ros2 / "images", ros2 / "points")) == 3


def test_bad_options_are_refused(tmp_path: Path) -> None:
    rig = _rig(tmp_path / "rig", ["1.png"], ["1.bin"])
    with pytest.raises(ValueError, match="--max-offset must be a positive number of seconds, got 0"):
        pair_by_time(rig, 0)
    with pytest.raises(ValueError, match="--stamps must be one of seconds, nanoseconds, sec.nsec"):
        pair_by_time(rig, 0.05, "ms")
    empty = _rig(tmp_path / "empty", ["1.png"], [])
    with pytest.raises(DataError, match="1 images and 0 scans: nothing to pair"):
        pair_by_time(empty, 0.05)


def test_a_scan_whose_nearest_image_is_taken_gets_its_next_nearest_free_one(tmp_path: Path) -> None:
    rig = _rig(tmp_path / "rig", _names(np.array([99.955, 100.01]), ".png"), _names(np.array([100.0, 100.012]), ".bin"))
    pairs = [(i.stem, s.stem) for i, s, _ in pair_by_time(rig, 0.05)]
    assert pairs == [(f"{T0 + 99.955:.6f}", f"{T0 + 100:.6f}"), (f"{T0 + 100.01:.6f}", f"{T0 + 100.012:.6f}")]


def test_ros2_names_and_a_second_format_for_the_scans(tmp_path: Path) -> None:
    # ROS 2's pointcloud_to_pcd: sec.nanosec, the nanoseconds not padded (13.7 ms is "13700000")
    ns = [137_000_00, 113_700_000, 213_700_000, 313_700_000, 413_700_000]
    scans = [f"{T0}.{n}.pcd" for n in ns]
    images = [f"{T0 * 10**9 + n + 3_000_000}.png" for n in ns]  # nanosecond names from another exporter
    rig = _rig(tmp_path / "rig", images, scans)
    frames = pair_by_time(rig, 0.01, "nanoseconds", "sec.nsec")
    assert [s.name for _, s, _ in frames] == scans and all(abs(o - 0.003) < 1e-9 for _, _, o in frames)
    seconds = _rig(tmp_path / "seconds", [f"{T0}.{n:09d}.png" for n in ns], scans)
    with pytest.warns(UserWarning, match="different lengths; if these are ROS 2's sec.nanosec names"):
        pair_by_time(seconds, 0.01)


@pytest.mark.parametrize(("names", "fmt", "message"), [
    (["1700000002_002000000.bin"], "nanoseconds", "ends in two numbers: if they are seconds and nanoseconds, pass "
                                                  "--stamps sec.nsec"),
    (["left_1700000000.5.bin", "right_1700000000.5.bin"], "seconds", "left_1700000000.5.bin and "
                                                                     "right_1700000000.5.bin name the same time"),
])
def test_ambiguous_scan_names_are_refused(tmp_path: Path, names: list[str], fmt: str, message: str) -> None:
    rig = _rig(tmp_path / "rig", ["1700000002.png"], names)
    with pytest.raises(DataError, match=message):
        pair_by_time(rig, 0.05, fmt)
    if fmt == "nanoseconds":
        assert stamp_of("1700000002_002000000", "sec.nsec", Path("x")) == Decimal("1700000002.002")


def test_frames_files_from_spreadsheets_and_stale_ones(tmp_path: Path) -> None:
    rig = _rig(tmp_path / "rig", ["a.png", "b.png"], ["a.bin", "b.bin"])
    csv = rig / "frames.csv"
    csv.write_text("\ufeffimage,points\na.png,a.bin\n", encoding="utf-8")  # a spreadsheet's byte-order mark
    assert len(read_frames_csv(csv, rig / "images", rig / "points")) == 1
    for text, message in [
        ("image;points\na.png;a.bin\n", r"the first line must be the header image,points\[,offset_s\] "
                                         r"\(separated by commas, not semicolons\)"),
        ("image,points\n../b.png,a.bin\n", "line 2: '../b.png' must be a file name in images/, not a path"),
        ("image,points\na.png,a.bin\nb.png,a.bin\n", "line 3: a.bin is listed twice"),
        ("image,points\nc.png,a.bin\n", r"line 2: .*images/c.png is missing; if files changed since frames.csv was "
                                         "written, pair again with `regnet pair"),
    ]:
        csv.write_text(text)
        with pytest.raises(DataError, match=rf"frames.csv: {message}"):
            read_frames_csv(csv, rig / "images", rig / "points")


def test_pair_refuses_what_it_cannot_write_or_read(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = _rig(tmp_path / "rig", ["1.png"], ["1.bin"])
    (rig / "frames.csv").mkdir()
    assert regnet_main(["pair", str(rig), "--force"]) == 2
    assert "frames.csv: exists and is not a file" in capsys.readouterr().err
    assert regnet_main(["pair", str(rig / "images" / "1.png")]) == 2
    assert "1.png: not a folder" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--max-offset must be a positive number of seconds, got inf"):
        pair_by_time(rig, float("inf"))


def test_pair_on_a_folder_without_images_says_what_it_pairs_regression(tmp_path, capsys):
    """`regnet pair` on a KITTI drive said only ".../images: missing folder" (found by a README walkthrough)."""
    drive = tmp_path / "2011_09_26_drive_0001_sync"
    (drive / "image_02" / "data").mkdir(parents=True)
    assert regnet_main(["pair", str(drive)]) == 2
    err = capsys.readouterr().err
    assert "no images/ folder; regnet pair pairs an own-rig folder's time-stamped images/ and points/" in err
    assert "a KITTI drive or sequence is paired by its frame numbers already" in err
    assert not (drive / "frames.csv").exists()


# --- gaps found by mutation testing ------------------------------------------------------------------------


def test_an_image_exactly_max_offset_from_its_scan_is_paired_on_either_side(tmp_path: Path, capsys) -> None:
    # "within" is inclusive, and 0.3 s is the decimal 0.3, not the float just below it
    rig = _rig(tmp_path / "rig", [f"{T0}.700000.png", f"{T0 + 10}.300000.png", f"{T0 + 20}.000000.png"],
               [f"{T0 + 1}.000000.bin", f"{T0 + 10}.000000.bin", f"{T0 + 20}.100000.bin"])
    frames = pair_by_time(rig, 0.3)
    assert [(i.name, s.name, o) for i, s, o in frames] == [
        (f"{T0}.700000.png", f"{T0 + 1}.000000.bin", -0.3), (f"{T0 + 10}.300000.png", f"{T0 + 10}.000000.bin", 0.3),
        (f"{T0 + 20}.000000.png", f"{T0 + 20}.100000.bin", -0.1)]
    assert pair_stamps([600, 1050], [300, 1000], 300) == {0: 0, 1: 1}  # the image exactly the limit after
    assert regnet_main(["pair", str(rig), "--max-offset", "0.3"]) == 0
    assert "|offset| median 300.0 ms, max 300.0 ms" in capsys.readouterr().out
    assert (rig / "frames.csv").read_text().splitlines()[1:] == [
        f"{T0}.700000.png,{T0 + 1}.000000.bin,-0.300000", f"{T0 + 10}.300000.png,{T0 + 10}.000000.bin,0.300000",
        f"{T0 + 20}.000000.png,{T0 + 20}.100000.bin,-0.100000"]


def test_images_named_in_nanoseconds_read_as_seconds_are_named(tmp_path: Path) -> None:
    images = [f"{int((T0 + s) * 10**9)}.png" for s in (0.0, 0.1)]
    rig = _rig(tmp_path / "rig", images, _names(np.array([0.0, 0.1]), ".bin"))
    with pytest.raises(DataError, match=r"the images' stamps are ~10⁹ times the scans': are they nanoseconds "
                                        r"\(--stamps nanoseconds, with --point-stamps for the scans' own\)\?$"):
        pair_by_time(rig, 0.05)


def test_frames_csv_names_with_spaces_after_the_commas_are_read_stripped(tmp_path: Path) -> None:
    rig = _rig(tmp_path / "rig", ["a.png"], ["a.bin"])
    csv = rig / "frames.csv"
    csv.write_text("image, points\n a.png , a.bin\n")
    assert read_frames_csv(csv, rig / "images", rig / "points") == [(rig / "images" / "a.png",
                                                                     rig / "points" / "a.bin")]
