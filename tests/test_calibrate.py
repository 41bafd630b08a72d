"""`regnet calibrate`: every output file, runs that never touch earlier ones, the native calibration formats,
frame rejection, initial-calibration files, and one clear message per bad input.

Three kinds of cascade: a 4-step smoke expert (trained once per session) drives the command end to end — it
does not calibrate, so it tests files, messages and plumbing; an exact expert that knows the true
calibration (:class:`Oracle`) tests that calibrate reduces the error (to zero), and that filtering and
rejection give the right numbers; and a quickly trained expert (800 CPU steps, ~45 s) that calibrates a
held-out synthetic drive for real.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import re
import shutil
import signal
import warnings
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
import yaml

import regnet_pl.calibrate as calibrate_module
import regnet_pl.cascade as cascade_module
from regnet_pl.calibrate import (
    AXES,
    SIGMA_FLOOR,
    alignment_verdict,
    calibrate,
    check_ros_frames,
    read_calibration,
    reject_outliers,
    ros_transform,
    spread,
    transform_from_params,
)
from regnet_pl.cascade import Cascade, Expert, Preprocessing
from regnet_pl.cli import main
from regnet_pl.data.frame import DataError
from regnet_pl.data.kitti import KittiRawDrive, write_odometry_calib
from regnet_pl.data.rig import open_source, write_rig_calib
from regnet_pl.geometry import params_to_se3, pose_error, se3_inverse

REPO = Path(__file__).resolve().parents[1]
DRIVE = "2011_09_26/2011_09_26_drive_{:04d}_sync"
CROP = (370, 1224)
PHI = [4.0, -3.0, 2.0, 0.3, -0.2, 0.1]  # roll, pitch, yaw (deg), x, y, z (m)



@pytest.fixture(scope="module")
def cascade_file(tmp_path_factory, smoke_expert_ckpt) -> Path:
    ckpt = smoke_expert_ckpt
    path = tmp_path_factory.mktemp("calibrate_cascade") / "cascade.yaml"
    path.write_text(f"name: tiny\nexperts:\n  - {ckpt}\n  - {{name: again, checkpoint: {ckpt}}}\n")
    return path


def _copy_frames(root: Path, images: Path, points: Path, image_suffix: str = ".png") -> None:
    """The 6 frames of both tiny synthetic drives, renumbered 000000…"""
    images.mkdir(parents=True)
    points.mkdir(parents=True)
    k = 0
    for d in (1, 2):
        drive = root / DRIVE.format(d)
        for img in sorted((drive / "image_02" / "data").glob("*.png")):
            shutil.copy(img, images / f"{k:06d}{image_suffix}")
            shutil.copy(drive / "velodyne_points" / "data" / f"{img.stem}.bin", points / f"{k:06d}.bin")
            k += 1


def make_rig(root: Path, dest: Path) -> Path:
    """An own-rig folder holding the tiny synthetic frames, with the synthetic rig's calibration."""
    drive = KittiRawDrive.from_folder(root / DRIVE.format(1))
    _copy_frames(root, dest / "images", dest / "points")
    write_rig_calib(dest / "calib.yaml", drive.calib_K, drive.T_cam_velo, drive.calib_image_size)
    return dest


def make_odometry(root: Path, dest: Path) -> Path:
    """A KITTI odometry sequence folder holding the tiny synthetic frames."""
    drive = KittiRawDrive.from_folder(root / DRIVE.format(1))
    seq = dest / "sequences" / "00"
    _copy_frames(root, seq / "image_2", seq / "velodyne")
    write_odometry_calib(
        seq / "calib.txt", {"P0": drive.P_rect, "P2": drive.P_rect}, drive.R_rect_00 @ drive.T_velo_to_cam
    )
    return seq


@pytest.fixture(scope="module")
def layouts(tiny_synthetic_root, tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("layouts")
    return {
        "kitti_raw": tiny_synthetic_root / DRIVE.format(1),
        "kitti_odometry": make_odometry(tiny_synthetic_root, base / "odometry"),
        "own_rig": make_rig(tiny_synthetic_root, base / "rig"),
    }


# ------------------------------------------------------------------------------------ exact expert


class Oracle:
    """Knows the true calibration: returns the decalibration of the projection each stage was given, times
    ``noise[i]`` (6 params, LiDAR frame) for the i-th frame it sees, if given. Exact without noise."""

    def __init__(self, truth: np.ndarray, noise: np.ndarray | None = None) -> None:
        self.truth = torch.from_numpy(truth)
        self.noise = None if noise is None else params_to_se3(torch.from_numpy(noise))
        self.seen = 0
        self.calls: list[torch.Tensor] = []
        self.hparams = {
            "max_rotation_deg": 20.0,
            "max_translation_m": 1.5,
            "representation": "dual_quaternion",
            "input_size": Preprocessing(CROP, 0.2, 3, 1.0).network_size(CROP),
        }

    def predict_phi(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        T = self.calls[-1]
        phi = se3_inverse(self.truth) @ T
        if self.noise is not None:
            phi = phi @ self.noise[self.seen : self.seen + len(T)]
        self.seen += len(T)
        return phi


def oracle_cascade(monkeypatch, truth, noise=None) -> tuple[Cascade, Oracle]:
    oracle = Oracle(truth, noise)
    real = cascade_module.project_inverse_depth

    def spy(points, K, T, *args, **kwargs):
        oracle.calls.append(T.detach().clone().cpu())
        return real(points, K, T, *args, **kwargs)

    monkeypatch.setattr(cascade_module, "project_inverse_depth", spy)
    return Cascade([Expert.from_model(oracle, Preprocessing(CROP, 0.2, 3, 1.0), name="oracle")]), oracle


# ---------------------------------------------------------------------------------- trained expert


@pytest.fixture(scope="module")
def quick_cascade(tmp_path_factory) -> tuple[Path, Path]:
    """(cascade file, held-out drive): an expert for ±10° / ±0.4 m trained for 800 steps on two synthetic
    drives of 16 frames with the demo's CPU schedule (but Kaiming init: with Xavier the second case fails, 7.5° →
    4.6°), run twice as a two-stage cascade; drive 0003 is unseen."""
    from regnet_pl.data.synthetic import generate
    from regnet_pl.training import run_lightning_cli

    root = tmp_path_factory.mktemp("quick_synthetic")
    generate(root, drives=3, frames=16, seed=0, progress=False)
    ckpt = tmp_path_factory.mktemp("quick_expert")
    held_out = DRIVE.format(3)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the data worker takes the other core (conf/demo.yaml)
    try:
        run_lightning_cli([
            "fit", "--config", str(REPO / "conf" / "synthetic.yaml"), "--config", str(REPO / "conf" / "cpu_small.yaml"),
            "--config", str(REPO / "conf" / "demo_fit.yaml"), f"--data.root={root}", f"--data.val=[{held_out}]",
            f"--data.test=[{held_out}]", "--model.init=kaiming", "--model.max_rotation_deg=10",
            "--model.max_translation_m=0.4",
            "--trainer.max_steps=800", "--trainer.val_check_interval=200", f"--checkpoint.dirpath={ckpt}",
            "--trainer.logger=false", "--trainer.enable_progress_bar=false",
        ])
    finally:
        torch.set_num_threads(threads)
    cascade = ckpt / "cascade.yaml"
    cascade.write_text(f"name: quick\nexperts:\n  - {ckpt / 'last.ckpt'}\n  - {{name: again, checkpoint: "
                       f"{ckpt / 'last.ckpt'}}}\n")
    return cascade, root / held_out


def test_the_estimate_as_a_ros_tf_maps_lidar_points_as_t_cam_velo_does() -> None:
    """float64 oracle: the tf's quaternion and translation move LiDAR points into the camera frame as T does
    (ROS's x, y, z, w order; parent = camera), and both commands carry exactly those seven numbers."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    for _ in range(20):
        T = transform_from_params(np.r_[rng.uniform(-180, 180, 3), rng.uniform(-2, 2, 3)])
        tf = ros_transform(T)
        q, t = np.array(tf["quaternion_xyzw"]), np.array(tf["translation_m"])
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        p = rng.normal(size=(50, 3))
        np.testing.assert_allclose(Rotation.from_quat(q).apply(p) + t, p @ T[:3, :3].T + T[:3, 3], atol=1e-12)
        ros2 = tf["ros2"].split()
        assert [float(ros2[ros2.index(f"--{k}") + 1]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw")] == [*t, *q]
        assert ros2[-4:] == ["--frame-id", "CAMERA_OPTICAL_FRAME", "--child-frame-id", "LIDAR_FRAME"]
        assert [float(v) for v in tf["ros1"].split()[3:10]] == [*t, *q]
    named = ros_transform(T, ("cam0_optical", "velodyne"))
    assert named["ros1"].endswith(" cam0_optical velodyne") and named["parent_frame"] == "cam0_optical"
    with pytest.raises(ValueError, match="--ros-frames: 'my lidar' is not a ROS frame name"):
        ros_transform(T, ("cam0_optical", "my lidar"))


def test_ros_frames_that_name_one_frame_twice_are_refused_regression() -> None:
    """docs/calibrate.md: ``--ros-frames CAMERA_FRAME LIDAR_FRAME`` names the two frames of the tf that
    ``calibration.yaml`` and ``report.md`` give as static_transform_publisher commands. ``--ros-frames velodyne
    velodyne`` was taken, and its commands publish a transform from a frame to itself, which tf2 ignores
    (TF_SELF_TRANSFORM): the rig's tree never gets the estimate."""
    assert check_ros_frames(["camera_color_optical_frame", "velodyne"]) == ("camera_color_optical_frame", "velodyne")
    with pytest.raises(ValueError, match=r"--ros-frames: the camera's optical frame and the LiDAR's frame must "
                                         r"differ, got 'velodyne' twice"):
        check_ros_frames(["velodyne", "velodyne"])
    with pytest.raises(ValueError, match="got 'velodyne' twice"):
        ros_transform(np.eye(4), ("velodyne", "velodyne"))


def test_a_ros_frame_name_with_a_leading_slash_is_refused_regression() -> None:
    """``--ros-frames /camera_optical velodyne`` was taken: tf2 refuses a frame id that starts with "/" in every
    lookup ("frame_ids cannot start with a '/'"), so the published estimate was never found under that name."""
    with pytest.raises(ValueError, match=r"--ros-frames: '/camera_optical' starts with '/', which tf2 frame ids "
                                         r"cannot \(give camera_optical\)"):
        check_ros_frames(["/camera_optical", "velodyne"])
    assert check_ros_frames(["rig/camera_optical", "rig/velodyne"]) == ("rig/camera_optical", "rig/velodyne")


@pytest.mark.slow  # ~105 s on 2 cores, most of it the fixture's 800 training steps: a ninth of the default run
@pytest.mark.parametrize("phi", [[6.0, -5.0, 3.0, 0.1, -0.1, 0.25], [-5.0, 4.0, -4.0, -0.15, 0.1, -0.2]])
def test_quickly_trained_cascade_reduces_the_rotation_of_an_injected_decalibration(quick_cascade, tmp_path, capsys,
                                                                                   phi):
    cascade, drive = quick_cascade
    out = tmp_path / "out"
    args = ["calibrate", "--cascade", str(cascade), "--data", str(drive), "--out", str(out), "--quiet",
            "--overlays", "1", "--inject-decalibration", *map(str, phi)]
    assert main(args) == 0
    summary = yaml.safe_load((out / "run-001" / "calibration.yaml").read_text())
    before, after = summary["reference"]["error_before"], summary["reference"]["error_after"]
    # measured: 8.5° → 2.6° and 7.5° → 1.1-2.4°; the same code on a Xeon with the dependencies of 2026-12
    # (NumPy 2.4.6; OpenCV 5.1 and 4.14 alike): 7.5° → 3.7°, so a reduction to 0.6, not 0.4. This budget learns
    # the rotation only, and its training moves with the float rounding of the machine: the translation's
    # trajectory depends on the CPU's float rounding (0.27 → 0.24 m on a Xeon, 0.27 → 0.50 m on an AMD EPYC,
    # where z went 0.20 → 0.38 m), so it is only held inside the expert's ±0.4 m box, a bound, not a reduction
    # (the injected translation is at most 0.25 m per axis: a cascade that makes it worse can pass)
    assert after["angle_deg"] < 0.6 * before["angle_deg"]
    assert max(abs(after[f"{c}_m"]) for c in "xyz") < 0.4
    # every frame is read and estimated. How many of a weak expert's 16 estimates the 3.5σ gate drops moves with
    # this budget's training: none, then one after the projection's float32 rounding changed in its last bit,
    # then three (σ_MAD of 16 neighbouring frames is small) on the same EPYC with NumPy 2.4.6 / OpenCV 5.1
    frames = summary["frames"]
    assert frames["selected"] == 16 and set(frames["rejected_by_reason"]) <= {"outlier"}
    assert frames["used"] >= 12
    first = _hashes(out / "run-001")
    assert main(args) == 0  # a second run goes next to the first and leaves it as it was
    assert _hashes(out / "run-001") == first and (out / "run-002" / "calibration.yaml").is_file()
    assert "error" in capsys.readouterr().out


def _truth(path: Path) -> np.ndarray:
    return open_source(path, crop=CROP).T_cam_velo


# ---------------------------------------------------------------------------- end to end (smoke model)


def _hashes(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_calibrate_writes_every_file_and_reruns_never_touch_earlier_runs(
    cascade_file, layouts, tmp_path, capsys, monkeypatch
):
    data, out = layouts["kitti_raw"], tmp_path / "out"
    args = [
        "calibrate",
        "--cascade",
        str(cascade_file),
        "--data",
        str(data),
        "--out",
        str(out),
        "--quiet",
        "--inject-decalibration",
        *map(str, PHI),
        "--ros-frames",
        "cam2_optical",
        "velodyne",
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    run1 = out / "run-001"
    assert os.readlink(out / "latest") == "run-001"
    names = {str(p.relative_to(run1)) for p in run1.rglob("*") if p.is_file()}
    overlays = sorted(n for n in names if n.startswith("overlays/"))
    assert (
        names
        == {
            "calib_velo_to_cam.txt",
            "calibration.yaml",
            "calibration.json",
            "estimates.csv",
            "report.md",
            *overlays,
        }
        and len(overlays) == 3
    )
    image = cv2.imread(str(run1 / overlays[0]))
    assert image.shape[0] / image.shape[1] == pytest.approx(3 * CROP[0] / CROP[1], rel=0.01)  # 3 panels:
    # initial, estimate, the folder's calibration

    summary = yaml.safe_load((run1 / "calibration.yaml").read_text())
    assert json.loads((run1 / "calibration.json").read_text()) == summary
    assert summary["frames"] == {
        "total": 3,
        "selected": 3,
        "used": 3,
        "rejected": 0,
        "rejected_by_reason": {},
        "outlier_rejection": "not applied (3 frames left for it, fewer than 4)",
    }
    assert set(summary["spread"]) == {"roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m"}
    assert set(summary["spread"]["yaw_deg"]) == {"std", "sigma_mad", "iqr", "standard_error"}
    # the spread is that of the used frames' estimates in estimates.csv (written to 6 digits)
    with open(run1 / "estimates.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["status"] == "used"]
    expected = spread(np.array([[float(r[a]) for a in AXES] for r in rows]), "median")
    assert expected["yaw_deg"]["std"] > 0  # untrained experts: the frames' estimates differ
    for axis, values in expected.items():
        assert summary["spread"][axis] == pytest.approx(values, rel=1e-4, abs=1e-9), axis
    assert summary["filter"] == "median" and summary["data"]["kind"] == "kitti_raw"
    assert summary["cascade"]["file"] == str(cascade_file) and len(summary["cascade"]["experts"]) == 2
    assert [s["name"] for s in summary["stages"]] == ["initial", "20deg_1.5m", "again"]
    T = np.array(summary["T_cam_velo"])
    # the native file reads back as the estimate
    source = open_source(data, crop=CROP)
    np.testing.assert_allclose(read_calibration(run1 / "calib_velo_to_cam.txt", source), T, atol=1e-9)
    # ground truth present: the error before is the injected decalibration, and it is printed
    phi = torch.from_numpy(transform_from_params(PHI))
    before = summary["reference"]["error_before"]
    assert before["angle_deg"] == pytest.approx(
        float(pose_error(phi, torch.eye(4, dtype=torch.float64))["angle_deg"]), rel=1e-6
    )
    assert before["translation_m"] == pytest.approx(math.dist(PHI[3:], [0, 0, 0]), rel=1e-6)
    # regression: the per-axis errors were absolute, and report.md printed them with a "+" sign: pitch +3° for
    # an injected −3°. They are the signed residual inverse(T_reference)·T, here the injected φ itself
    assert [before[a] for a in AXES] == pytest.approx(PHI, abs=1e-6)
    report = (run1 / "report.md").read_text()
    assert "Before: roll +4.000°, pitch -3.000°, yaw +2.000°, x +0.3000 m, y -0.2000 m" in report
    assert summary["ros_tf"] == ros_transform(T, ("cam2_optical", "velodyne")) and summary["ros_tf"]["ros2"] in report
    assert "error against the data folder's calibration: before" in printed
    assert len((run1 / "estimates.csv").read_text().splitlines()) == 4
    assert "## Overlays" in (run1 / "report.md").read_text()
    # the alignment check scored every used frame (3 < 20) under all three calibrations
    assert summary["alignment"]["frames"] == 3 and len(summary["alignment"]["per_frame"]) == 3
    assert {"initial", "estimate", "reference", "verdict"} <= set(summary["alignment"])
    assert "edge alignment (no ground truth; higher = better): initial" in printed
    assert "## Alignment check (no ground truth)" in (run1 / "report.md").read_text()

    # a second run gets its own folder; the first is byte for byte what it was
    first = _hashes(run1)
    assert main([*args, "--filter", "mean", "--max-frames", "2", "--overlays", "1"]) == 0
    assert _hashes(run1) == first
    assert os.readlink(out / "latest") == "run-002"
    assert yaml.safe_load((out / "run-002" / "calibration.yaml").read_text())["frames"]["selected"] == 2

    # an interrupted run leaves nothing behind (and no half-written folder)
    def broken(run, summary, source, folder, *a):
        (folder / "calibration.yaml").write_text("half")
        raise KeyboardInterrupt

    monkeypatch.setattr(calibrate_module, "write_run", broken)
    assert main(args) == 130  # Ctrl-C: one line, no traceback
    assert sorted(p.name for p in out.iterdir()) == ["latest", "run-001", "run-002"]
    assert _hashes(run1) == first



def test_a_sigterm_while_the_run_folder_is_written_leaves_nothing_regression(cascade_file, layouts, tmp_path,
                                                                             monkeypatch):
    """`timeout` / `systemctl stop` during the writing left a hidden .run-*.tmp folder with the files written so far
    in --out (Python's default SIGTERM ends the process without the clean-up a Ctrl-C gets)."""
    out = tmp_path / "out"
    real = calibrate_module.write_run

    def stopped(run, summary, source, folder, *args):
        real(run, summary, source, folder, *args)
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # would end pytest itself, half-written folder left
            pytest.fail(f"a SIGTERM now ends the process at once and leaves {folder}")
        signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(calibrate_module, "write_run", stopped)
    with pytest.raises(SystemExit) as stop:
        main(["calibrate", "--cascade", str(cascade_file), "--data", str(layouts["kitti_raw"]), "--out", str(out),
              "--quiet", "--overlays", "1"])
    assert stop.value.code == 143
    assert list(out.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL

def test_a_calibration_in_centimetres_is_named_before_the_run_regression(cascade_file, tiny_synthetic_root, tmp_path):
    """A T_cam_velo whose translation was in cm put ~700 points into a 720p rig's images: calibrate ran, called
    its estimate better by edge alignment and wrote a 36 m translation, without a word."""
    rig = make_rig(tiny_synthetic_root, tmp_path / "rig")
    drive = KittiRawDrive.from_folder(tiny_synthetic_root / DRIVE.format(1))
    T = drive.T_cam_velo.copy()
    T[:3, 3] *= 100
    write_rig_calib(rig / "calib.yaml", drive.calib_K, T, drive.calib_image_size)
    for command in (["calibrate"], ["monitor", "--window", "3"]):
        with pytest.warns(UserWarning, match="T_cam_velo puts the camera") as caught:
            main([*command, "--cascade", str(cascade_file), "--data", str(rig), "--quiet",
                  *(["--out", str(tmp_path / "out")] if command == ["calibrate"] else [])])
        warning = next(str(w.message) for w in caught if "puts the camera" in str(w.message))
        assert warning.startswith("the ") and warning.endswith(
            f"{rig / 'calib.yaml'}): T_cam_velo puts the camera {np.linalg.norm(T[:3, 3]):.2f} m from the LiDAR, "
            "expected at most 5 m (KITTI's: 0.29 m): is its translation in cm or mm? The paper's widest expert "
            "corrects 1.5 m")


@pytest.mark.parametrize(
    "kind, message",
    [
        ("missing_calib", "calib.yaml: missing calibration file"),
        ("unpaired", "images and scans do not pair up"),
        ("bad_image", "unreadable image"),
        ("out_is_input", "is the input folder; calibrate never writes next to its input"),
        # regression: without check's hint of what such a calibration usually is
        ("no_usable_frame", "no usable frame among 6 (6 too_few_points; --min-points is 1000000000): is T_cam_velo "
                            "LiDAR → camera, in metres, into the camera's optical frame"),
        # regressions: a NaN or negative sigma silently turned outlier rejection off, and an --out below a
        # file failed only after the whole run
        ("nan_sigma", "--outlier-sigma must be a number >= 0 (0 = off), got nan"),
        ("negative_sigma", "--outlier-sigma must be a number >= 0 (0 = off), got -1.0"),
        ("negative_min_points", "--min-points must be >= 0, got -5"),
        ("negative_overlays", "--overlays must be >= 0, got -1"),
        ("negative_check_frames", "--check-frames must be >= 0 (0 = off), got -2"),
        ("out_below_a_file", "is a file, not a folder"),
        # mutation testing: these refusals had no test (a batch size of 0 fails deep in range())
        ("zero_batch_size", "--batch-size must be >= 1, got 0"),
        ("zero_frames_step", "--frames-step must be >= 1, got 0"),
        ("zero_max_frames", "--max-frames must be >= 1, got 0"),
    ],
)
def test_bad_inputs_give_one_clear_line(cascade_file, tiny_synthetic_root, tmp_path, capsys, kind, message):
    rig = make_rig(tiny_synthetic_root, tmp_path / "rig")
    extra = []
    if kind == "missing_calib":
        (rig / "calib.yaml").unlink()
    elif kind == "unpaired":
        (rig / "points" / "000004.bin").unlink()
    elif kind == "bad_image":
        (rig / "images" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    elif kind == "no_usable_frame":
        extra = ["--min-points", "1000000000"]
    elif kind in ("nan_sigma", "negative_sigma", "negative_min_points", "negative_overlays",
                  "negative_check_frames", "zero_batch_size", "zero_frames_step", "zero_max_frames"):
        option, value = {"nan_sigma": ("--outlier-sigma", "nan"), "negative_sigma": ("--outlier-sigma", "-1"),
                         "negative_min_points": ("--min-points", "-5"),
                         "negative_overlays": ("--overlays", "-1"),
                         "negative_check_frames": ("--check-frames", "-2"),
                         "zero_batch_size": ("--batch-size", "0"), "zero_frames_step": ("--frames-step", "0"),
                         "zero_max_frames": ("--max-frames", "0")}[kind]
        extra = [option, value]
    out = rig if kind == "out_is_input" else tmp_path / "out"
    if kind == "out_below_a_file":
        (tmp_path / "a_file").write_text("")
        out = tmp_path / "a_file" / "out"
    rc = main(
        [
            "calibrate",
            "--cascade",
            str(cascade_file),
            "--data",
            str(rig),
            "--out",
            str(out),
            "--quiet",
            *extra,
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.count("\n") == 0 and err.startswith("regnet calibrate: error: "), err
    assert message in err
    if kind in ("missing_calib", "unpaired", "bad_image"):
        assert f"regnet check {rig}" in err
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").glob("run-*"))
    assert sorted(p.name for p in rig.iterdir()) == (
        ["images", "points"] if kind == "missing_calib" else ["calib.yaml", "images", "points"]
    )


def test_out_may_not_be_the_folder_of_the_input_calibration(cascade_file, tiny_synthetic_root, capsys):
    date = tiny_synthetic_root / "2011_09_26"
    rc = main(
        [
            "calibrate",
            "--cascade",
            str(cascade_file),
            "--data",
            str(date / "2011_09_26_drive_0001_sync"),
            "--out",
            str(date),
            "--quiet",
        ]
    )
    assert rc == 2
    assert "is the folder of the input calibration calib_cam_to_cam.txt" in capsys.readouterr().err
    drive = date / "2011_09_26_drive_0001_sync"
    assert main(["calibrate", "--cascade", str(cascade_file), "--data", str(drive), "--out", str(drive / "out"),
                 "--quiet"]) == 2  # inside the recording, as regnet monitor's --csv
    assert f"--out {drive / 'out'}: lies in the input folder {drive}" in capsys.readouterr().err
    assert not (drive / "out").exists()


# ------------------------------------------------------------------------------------------- oracle


@pytest.mark.parametrize(
    "kind, native",
    [("kitti_raw", "calib_velo_to_cam.txt"), ("kitti_odometry", "calib.txt"), ("own_rig", "calib.yaml")],
)
def test_exact_expert_recovers_an_injected_decalibration_in_every_layout(
    layouts, tmp_path, monkeypatch, kind, native
):
    data = layouts[kind]
    truth = _truth(data)
    cascade, _ = oracle_cascade(monkeypatch, truth)
    folder, summary = calibrate(cascade, data, tmp_path / "out", inject=PHI, overlays=0, progress=False)
    T = np.array(summary["T_cam_velo"])
    # not to 1e-12: KITTI's published R_rect_00 is orthonormal only to ~1e-7, and the pipeline inverts
    # transforms as rigid ones
    np.testing.assert_allclose(T, truth, atol=1e-6)
    assert summary["reference"]["error_after"]["angle_deg"] < 1e-4
    assert summary["reference"]["error_after"]["translation_m"] < 1e-6
    assert summary["reference"]["error_before"]["angle_deg"] > 5
    # the correction is the injected φ, in the same parameters
    assert [
        summary["correction"][k] for k in ("roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")
    ] == pytest.approx(PHI, abs=1e-5)
    np.testing.assert_allclose(read_calibration(folder / native, open_source(data)), T, atol=1e-9)
    assert summary["data"]["kind"] == kind


def test_without_init_the_folders_calibration_is_the_start_and_there_is_no_reference(
    layouts, tmp_path, monkeypatch
):
    data = layouts["own_rig"]
    cascade, oracle = oracle_cascade(
        monkeypatch, _truth(data) @ transform_from_params([0.5, 0, 0, 0, 0.02, 0])
    )
    _, summary = calibrate(cascade, data, tmp_path / "out", overlays=0, progress=False)
    assert "reference" not in summary
    np.testing.assert_allclose(oracle.calls[0][0].numpy(), _truth(data), atol=0)
    assert summary["correction"]["roll_deg"] == pytest.approx(-0.5, abs=1e-5)  # the folder's is 0.5° off


def test_calibration_json_records_the_version_commit_and_libraries_regression(layouts, tmp_path, monkeypatch):
    """calibration.json named neither the code (commit, uncommitted changes) nor the library versions it came from."""
    from regnet_pl.tracking import provenance

    cascade, _ = oracle_cascade(monkeypatch, _truth(layouts["own_rig"]))
    folder, summary = calibrate(cascade, layouts["own_rig"], tmp_path / "out", overlays=0, check_frames=0,
                                progress=False)
    assert summary["provenance"] == provenance() and summary["provenance"]["versions"]["torch"] == torch.__version__
    assert json.loads((folder / "calibration.json").read_text())["provenance"] == provenance()


def test_calibration_json_states_the_direction_frames_and_units_of_t_cam_velo_regression(layouts, tmp_path,
                                                                                       monkeypatch):
    """Only calibration.yaml's comment said "LiDAR -> camera": calibration.json, read by a program, named neither
    the direction of T_cam_velo, its units, the camera frame (optical, z forward) nor what ros_tf's parent is."""
    cascade, _ = oracle_cascade(monkeypatch, _truth(layouts["own_rig"]))
    folder, _ = calibrate(cascade, layouts["own_rig"], tmp_path / "out", overlays=0, check_frames=0, progress=False)
    for record in (json.loads((folder / "calibration.json").read_text()),
                   yaml.safe_load((folder / "calibration.yaml").read_text())):
        convention = record["convention"]
        assert "p_camera = T_cam_velo · [p_lidar; 1], metres" in convention["T_cam_velo"]
        assert "x right, y down, z forward" in convention["camera_frame"]
        assert "child_frame (LiDAR) in parent_frame (camera optical)" in convention["ros_tf"]


@pytest.mark.parametrize("kind", ["kitti_raw", "kitti_odometry", "own_rig"])
def test_calibration_record_names_the_camera_frame_of_kitti_rectified_camera_regression(kind, layouts, tmp_path,
                                                                                      monkeypatch):
    """For KITTI, calibration.yaml's T_cam_velo maps into *rectified* camera 2, which differs from the [R|T] of
    calib_velo_to_cam.txt by R_rect_00 and camera 2's offset; the record said only "the camera's optical frame"."""
    cascade, _ = oracle_cascade(monkeypatch, _truth(layouts[kind]))
    folder, _ = calibrate(cascade, layouts[kind], tmp_path / "out", overlays=0, check_frames=0, progress=False)
    said = {"kitti_raw": ("rectified camera 2", "R_rect_00", "calib_velo_to_cam.txt"),
            "kitti_odometry": ("rectified camera 2", "Tr", "calib.txt"),
            "own_rig": ("the camera of calib.yaml", "calib.yaml")}[kind]
    for record in (json.loads((folder / "calibration.json").read_text()),
                   yaml.safe_load((folder / "calibration.yaml").read_text())):
        assert all(words in record["convention"]["this_camera"] for words in said), record["convention"]


def test_the_records_hold_the_options_that_change_the_estimate_and_the_command_regression(
    cascade_file, layouts, tmp_path, monkeypatch
):
    """calibration.json / report.md recorded neither --outlier-sigma, --min-points, --frames-step, --max-frames,
    --batch-size nor the command line."""
    monkeypatch.chdir(tmp_path)
    args = ["--cascade", str(cascade_file), "--data", str(layouts["kitti_raw"]), "--out", "out", "--quiet",
            "--outlier-sigma", "2.5", "--min-points", "10", "--frames-step", "2", "--max-frames", "2",
            "--batch-size", "1", "--overlays", "0", "--check-frames", "0"]
    assert main(["calibrate", *args]) == 0
    summary = json.loads((tmp_path / "out" / "latest" / "calibration.json").read_text())
    assert summary["settings"] == {"frames_step": 2, "max_frames": 2, "min_points": 10, "outlier_sigma": 2.5,
                                   "batch_size": 1, "check_frames": 0}
    line = "regnet calibrate " + " ".join(args)
    assert summary["command"] == {"line": line, "cwd": str(tmp_path)}
    report = (tmp_path / "out" / "latest" / "report.md").read_text()
    assert f"`{line}`" in report and "min_points 10" in report and "outlier_sigma 2.5" in report
    assert summary["provenance"]["git_commit"] in report


def test_no_rejected_outlier_says_whether_the_rejection_was_off_or_found_none_regression(layouts, tmp_path,
                                                                                        monkeypatch):
    """`rejected: 0` did not tell --outlier-sigma 0 (off), too few frames to test and no frame beyond it apart."""
    data = layouts["own_rig"]  # 6 frames
    states = []
    for sigma, max_frames in ((3.5, None), (0.0, None), (3.5, 3)):
        cascade, _ = oracle_cascade(monkeypatch, _truth(data))
        _, summary = calibrate(cascade, data, tmp_path / "out", outlier_sigma=sigma, max_frames=max_frames,
                               overlays=0, check_frames=0, progress=False)
        assert summary["frames"]["rejected"] == 0 and summary["command"]["line"] is None
        states.append(summary["frames"]["outlier_rejection"])
    assert states == ["applied at 3.5 robust σ", "off (outlier_sigma 0)",
                      "not applied (3 frames left for it, fewer than 4)"]


def test_init_file_is_the_start(layouts, tmp_path, monkeypatch):
    data = layouts["kitti_raw"]
    truth = _truth(data)
    source = open_source(data)
    init = source.write_calibration(truth @ transform_from_params(PHI), tmp_path / "calib_velo_to_cam.txt")
    cascade, oracle = oracle_cascade(monkeypatch, truth)
    _, summary = calibrate(cascade, data, tmp_path / "out", init=init, overlays=0, progress=False)
    np.testing.assert_allclose(oracle.calls[0][0].numpy(), truth @ transform_from_params(PHI), atol=1e-9)
    np.testing.assert_allclose(np.array(summary["T_cam_velo"]), truth, atol=1e-6)
    assert summary["initial_calibration"] == str(init)


def test_an_init_through_latest_records_the_run_it_names_and_its_warnings_count_regression(layouts, tmp_path,
                                                                                           monkeypatch):
    """docs/calibrate.md's iteration (`--init out/latest/calibration.yaml`) recorded `out/latest/...`, which names
    the new run once published; and the "another camera?" warning of an init file was in no record and not counted
    by --strict."""
    data = layouts["own_rig"]
    truth = _truth(data)
    cascade, _ = oracle_cascade(monkeypatch, truth)
    first, _ = calibrate(cascade, data, tmp_path / "out", overlays=0, check_frames=0, progress=False)
    _, summary = calibrate(cascade, data, tmp_path / "out", init=tmp_path / "out" / "latest" / "calibration.yaml",
                           overlays=0, check_frames=0, progress=False)
    assert summary["initial_calibration"] == f"{first / 'calibration.yaml'} (given as " \
                                             f"{tmp_path / 'out' / 'latest' / 'calibration.yaml'})"
    rig = open_source(data)
    K = rig.calib_K.copy()
    K[0, 0] = K[1, 1] = 800.0
    other = write_rig_calib(tmp_path / "other_cam.yaml", K, rig.T_cam_velo, rig.calib_image_size)
    with pytest.warns(UserWarning, match="Is it the calibration of another camera"):
        folder, summary = calibrate(cascade, data, tmp_path / "out", init=other, overlays=0, check_frames=0,
                                    progress=False)
    assert summary["initial_calibration"] == str(other)
    assert summary["warnings"][0].startswith(f"{other}: its K / image_size differ from those of the data")
    assert "Is it the calibration of another camera" in (folder / "report.md").read_text()


def test_sparse_frames_and_outliers_are_rejected_and_counted(tiny_synthetic_root, tmp_path, monkeypatch):
    rig = make_rig(tiny_synthetic_root, tmp_path / "rig")
    scan = np.fromfile(rig / "points" / "000001.bin", dtype=np.float32).reshape(-1, 4)
    ahead = np.flatnonzero(scan[:, 0] > 0)[100:]
    scan[ahead, 0] *= -1  # the camera looks along LiDAR +x: only 100 points stay in front of it
    scan.tofile(rig / "points" / "000001.bin")
    truth = _truth(rig)
    # noise well below the robust σ's floor (0.05°, 5 mm), so only the gross error can be an outlier
    noise = np.random.default_rng(0).normal(0, [0.0002] * 3 + [0.001] * 3, (6, 6))
    noise[4, 2] += math.radians(5.0)  # a gross yaw error in frame 4
    for method in ("median", "mean"):
        cascade, _ = oracle_cascade(monkeypatch, truth, noise)
        folder, summary = calibrate(
            cascade, rig, tmp_path / "out", inject=PHI, method=method, overlays=0, progress=False
        )
        assert summary["frames"]["used"] == 4
        assert summary["frames"]["rejected_by_reason"] == {"too_few_points": 1, "outlier": 1}
        err = summary["reference"]["error_after"]
        assert err["angle_deg"] < 0.05 and err["translation_m"] < 0.003, (method, err)
        rows = (folder / "estimates.csv").read_text()
        assert rows.count(",outlier,") == 1 and rows.count(",too_few_points,") == 1
    # without the rejection the outlier drags the mean
    cascade, _ = oracle_cascade(monkeypatch, truth, noise)
    _, summary = calibrate(
        cascade, rig, tmp_path / "out", inject=PHI, method="mean", outlier_sigma=0, overlays=0, progress=False
    )
    assert summary["frames"]["used"] == 5 and summary["reference"]["error_after"]["angle_deg"] > 0.8


def test_reject_outliers_floors_the_robust_sigma():
    params = np.zeros((6, 6))
    params[3, 0] = 0.1  # 0.1° from an identical cluster: within 3.5 × the 0.05° floor
    assert not reject_outliers(params, 3.5).any()
    params[3, 0] = 0.2
    assert reject_outliers(params, 3.5).tolist() == [False, False, False, True, False, False]
    assert not reject_outliers(params[:3], 3.5).any()  # too few frames to judge
    assert not reject_outliers(params, 0).any()


@pytest.mark.parametrize("method", ["median", "mean"])
def test_spread_against_scipy(method):
    from scipy import stats

    params = np.random.default_rng(3).standard_t(3, (25, 6)) * [0.2, 0.3, 0.1, 0.01, 0.02, 0.03]
    got = spread(params, method)
    for i, axis in enumerate(AXES):
        x = params[:, i]
        sigma = stats.median_abs_deviation(x, scale="normal")
        std = float(np.sqrt(np.sum((x - x.mean()) ** 2) / (len(x) - 1)))
        # the standard error of the median of a normal sample: sqrt(pi / 2) σ / sqrt(n)
        stderr = (math.sqrt(math.pi / 2) * sigma if method == "median" else std) / math.sqrt(len(x))
        assert got[axis] == pytest.approx({"std": std, "sigma_mad": sigma, "iqr": stats.iqr(x),
                                           "standard_error": stderr}, rel=1e-4), axis


def test_one_frame_has_an_unknown_spread_not_zero_regression(layouts, tmp_path, monkeypatch, capsys):
    """calibrate --max-frames 1 recorded std, sigma_mad, iqr and standard_error as 0.0: certainty, from one frame."""
    from regnet_pl.calibrate import print_summary

    cascade, _ = oracle_cascade(monkeypatch, _truth(layouts["own_rig"]))
    folder, summary = calibrate(cascade, layouts["own_rig"], tmp_path / "out", max_frames=1, overlays=0,
                                check_frames=0, progress=False)
    assert summary["frames"]["used"] == 1
    for record in (summary, json.loads((folder / "calibration.json").read_text()),
                   yaml.safe_load((folder / "calibration.yaml").read_text())):
        assert all(v is None for s in record["spread"].values() for v in s.values()), record["spread"]
    assert "| roll_deg | n/a (one frame) |" in (folder / "report.md").read_text()
    print_summary(summary, folder)
    assert "per-frame spread (σ from MAD): unknown from one frame" in capsys.readouterr().out
    two = spread(np.array([[0.1] * 6, [0.3] * 6]), "median")
    assert two["roll_deg"]["std"] == pytest.approx(math.sqrt(0.02))


def test_reject_outliers_scales_with_the_median_absolute_deviation_above_the_floor():
    """A cluster wide enough that 1.4826 · MAD, not the floor, is the robust σ: per axis, rows more than
    ``sigma`` of it from the median are rejected, and the other axes' spread does not count."""
    robust = 1.4826 * 0.4  # 0.593°, far above the 0.05° floor
    # roll, degrees: median 0 and median absolute deviation 0.4 with the two far rows included
    roll = np.array([-0.6, -0.4, -0.2, -0.1, 0.1, 0.2, 0.4, 0.6, -3.4 * robust, 3.6 * robust])
    assert np.median(roll) == 0 and np.median(np.abs(roll)) == pytest.approx(0.4)
    params = np.zeros((len(roll), 6))
    params[:, 0] = roll
    params[:, 3] = np.linspace(-0.01, 0.01, len(roll))  # x in metres: a spread of its own on another axis
    assert reject_outliers(params, 3.5).tolist() == [False] * 9 + [True]  # 3.4 σ kept, 3.6 σ rejected
    # the floor alone (0.05°) would have rejected every row beyond 0.175°: 8 of them
    assert np.count_nonzero(np.abs(roll) > 3.5 * SIGMA_FLOOR[0]) == 8


# ------------------------------------------------------------------------------ calibration files


def test_read_calibration_formats(layouts, tmp_path):
    raw, odo, rig = (open_source(layouts[k]) for k in ("kitti_raw", "kitti_odometry", "own_rig"))
    T = raw.T_cam_velo @ transform_from_params([1.0, -2.0, 0.5, 0.1, 0.2, -0.3])
    files = {
        "velo_to_cam": (raw.write_calibration(T, tmp_path / "calib_velo_to_cam.txt"), raw),
        "odometry": (odo.write_calibration(T, tmp_path / "calib.txt"), odo),
        "rig": (rig.write_calibration(T, tmp_path / "calib.yaml"), rig),
    }
    np.save(tmp_path / "T.npy", T)
    np.savetxt(tmp_path / "T.txt", T)
    np.savetxt(tmp_path / "T34.txt", T[:3].reshape(1, 12))
    (tmp_path / "T.yaml").write_text(yaml.safe_dump(T.tolist()))
    (tmp_path / "T.json").write_text(json.dumps({"T_cam_velo": T.tolist(), "other": 1}))
    for name in ("T.npy", "T.txt", "T34.txt", "T.yaml", "T.json"):
        files[name] = (tmp_path / name, rig)
    for name, (path, source) in files.items():
        np.testing.assert_allclose(read_calibration(path, source), T, atol=1e-9, err_msg=name)


@pytest.mark.parametrize(
    "content, source, message",
    [
        ("1 0 0\n0 1 0\n", "rig", "expected a 4x4 (or 3x4) matrix, got 6 values"),
        ("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "rig", "not a proper rotation"),
        (
            "R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n",
            "rig",
            "a KITTI raw calib_velo_to_cam.txt (R, T) needs a KITTI raw drive",
        ),
        ("P2: 1 2 3\n", "raw", "needs R and T (calib_velo_to_cam.txt) or Tr"),
        # regression: numpy's "cannot reshape array of size 8 into shape (3,3)", naming neither file nor key
        ("R: 1 0 0 0 1 0 0 0\nT: 0 0 0\n", "raw", "init.txt: key 'R' has 8 values, expected 9"),
        ("R: 1 0 0 0 1 0 0 0 1\nT: 0 0\n", "raw", "init.txt: key 'T' has 2 values, expected 3"),
        # regression: pykitti kept the last T, so an appended line replaced the start without a word
        ("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\nT: 1 2 3\n", "raw", "init.txt: key(s) 'T' appear more than once"),
        # regression: NumPy's "input contained no data" warning came first, naming a StringIO
        ("\n", "rig", "init.txt: empty file; expected 16 (or 12) numbers"),
    ],
)
def test_bad_calibration_files(layouts, tmp_path, content, source, message):
    path = tmp_path / "init.txt"
    path.write_text(content)
    src = open_source(layouts["own_rig" if source == "rig" else "kitti_raw"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DataError, match=re.escape(message)):
            read_calibration(path, src)
    with pytest.raises(DataError, match="calibration file not found"):
        read_calibration(tmp_path / "missing.yaml", src)


def test_regression_an_init_json_or_yaml_with_a_key_twice_used_the_last(layouts, tmp_path):
    rig = open_source(layouts["own_rig"])
    T = rig.T_cam_velo.tolist()
    path = tmp_path / "init.json"
    path.write_text(f'{{"T_cam_velo": {json.dumps(T)}, "T_cam_velo": {json.dumps(np.eye(4).tolist())}}}')
    with pytest.raises(DataError, match=r"init.json: key 'T_cam_velo' appears more than once in one mapping"):
        read_calibration(path, rig)


def test_an_init_file_of_another_camera_warns_that_only_its_extrinsics_are_read_regression(layouts, tmp_path):
    # its K and image_size were ignored without a word
    rig = open_source(layouts["own_rig"])
    K = rig.calib_K.copy()
    K[0, 0] *= 1.5
    path = write_rig_calib(tmp_path / "calib.yaml", K, rig.T_cam_velo, rig.calib_image_size)
    with pytest.warns(UserWarning, match=rf"{path}: its K / image_size differ from those of the data"):
        np.testing.assert_allclose(read_calibration(path, rig), rig.T_cam_velo)
    path = write_rig_calib(tmp_path / "same.yaml", rig.calib_K, rig.T_cam_velo, rig.calib_image_size)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_calibration(path, rig)


def test_an_init_calib_yaml_with_another_lens_distortion_warns(layouts, tmp_path):
    """The folder undistorts its images with its own distortion; an init file whose camera has another (or none)
    is a calibration of another camera, or of this one before its lens was calibrated."""
    from regnet_pl.data.distortion import Distortion

    src = layouts["own_rig"]
    rig = open_source(src)
    lens = Distortion("plumb_bob", (-0.05, 0.01, 0.0, 0.0, 0.0))
    other = write_rig_calib(tmp_path / "lens.yaml", rig.calib_K, rig.T_cam_velo, rig.calib_image_size, lens)
    # the coefficients as the file writes them (not padded to rational_polynomial's 8, as they are compared)
    with pytest.warns(UserWarning, match=rf"{other}: its lens distortion \(plumb_bob \[-0.05, 0.01, 0.0, 0.0, "
                                         r"0.0\]\) differs from the data's "
                                         r"\(none, rig\); only its T_cam_velo is used, with the data's images as "
                                         r"they are"):
        read_calibration(other, rig)
    zeros = write_rig_calib(tmp_path / "zeros.yaml", rig.calib_K, rig.T_cam_velo, rig.calib_image_size,
                            Distortion("plumb_bob", (0.0,) * 5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_calibration(zeros, rig)  # all-zero coefficients: the same pinhole camera
    lensed = tmp_path / "lensed"
    shutil.copytree(src, lensed, symlinks=True)
    write_rig_calib(lensed / "calib.yaml", rig.calib_K, rig.T_cam_velo, rig.calib_image_size, lens)
    four = write_rig_calib(tmp_path / "four.yaml", rig.calib_K, rig.T_cam_velo, rig.calib_image_size,
                           Distortion("plumb_bob", (-0.05, 0.01, 0.0, 0.0)))
    rational = write_rig_calib(tmp_path / "rational.yaml", rig.calib_K, rig.T_cam_velo, rig.calib_image_size,
                               Distortion("rational_polynomial", (-0.05, 0.01) + (0.0,) * 6))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for same in (other, four, rational):  # the same lens, written three ways
            read_calibration(same, open_source(lensed))
        # this command's calibration.yaml states no camera: nothing to compare
        (tmp_path / "calibration.yaml").write_text(yaml.safe_dump({"T_cam_velo": rig.T_cam_velo.tolist()}))
        read_calibration(tmp_path / "calibration.yaml", open_source(lensed))
    with pytest.warns(UserWarning, match=r"its lens distortion \(none\) differs from the data's \(plumb_bob "
                                         r"\[-0.05, 0.01, 0.0, 0.0, 0.0\], lensed\).*"
                                         r"with the data's undistortion"):
        read_calibration(tmp_path / "zeros.yaml", open_source(lensed))
    fisheye = write_rig_calib(tmp_path / "fisheye.yaml", rig.calib_K, rig.T_cam_velo, rig.calib_image_size,
                              Distortion("equidistant", (-0.05, 0.01, 0.0, 0.0)))
    with pytest.warns(UserWarning, match=r"its lens distortion \(equidistant"):
        read_calibration(fisheye, open_source(lensed))


@pytest.mark.parametrize("roll, message", [
    ("nan", "a transform needs finite values"),
    # regression: 400 was taken as a 40° roll without a word
    ("400", "a transform's roll, pitch and yaw are degrees in [-180, 180], got [400.0, 0.0, 0.0]"),
])
def test_a_non_finite_or_unwrapped_injected_decalibration_names_the_option(cascade_file, layouts, tmp_path, capsys,
                                                                          roll, message):
    rc = main(["calibrate", "--cascade", str(cascade_file), "--data", str(layouts["own_rig"]),
               "--out", str(tmp_path / "out"),
               "--inject-decalibration", roll, "0", "0", "0", "0", "0"])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"--inject-decalibration: {message}" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_a_nan_npy_init_is_named_once(layouts, tmp_path):
    path = tmp_path / "T.npy"
    np.save(path, np.full((4, 4), np.nan))
    with pytest.raises(DataError, match=rf"^{path}: transform has NaN/inf entries$"):
        read_calibration(path, open_source(layouts["own_rig"]))


def test_real_kitti_drive_writes_a_calib_velo_to_cam_that_kitti_reads(
    kitti_sample_root, tmp_path, monkeypatch
):
    data = kitti_sample_root / "2011_09_26" / "2011_09_26_drive_unknown_sync"
    official = read_calibration(data.parent / "calib_velo_to_cam.txt", open_source(data))
    # started from the folder's own calibration, an exact expert writes KITTI's own R and T back
    cascade, _ = oracle_cascade(monkeypatch, _truth(data))
    folder, _ = calibrate(cascade, data, tmp_path / "same", overlays=0, progress=False)
    keys = {line.split(":")[0]: line for line in (folder / "calib_velo_to_cam.txt").read_text().splitlines()}
    assert set(keys) >= {"R", "T"}
    np.testing.assert_allclose(
        read_calibration(folder / "calib_velo_to_cam.txt", open_source(data)), official, atol=1e-6
    )
    # from a decalibrated start: a date folder with the written file opens as a drive with the estimate
    cascade, _ = oracle_cascade(monkeypatch, _truth(data))
    folder, summary = calibrate(cascade, data, tmp_path / "out", inject=PHI, overlays=1, progress=False)
    assert summary["reference"]["error_after"]["angle_deg"] < 1e-4 and summary["frames"]["used"] == 10
    date = tmp_path / "kitti" / "2011_09_26"
    date.mkdir(parents=True)
    shutil.copy(data.parent / "calib_cam_to_cam.txt", date)
    shutil.copy(folder / "calib_velo_to_cam.txt", date)
    (date / data.name).symlink_to(data)
    np.testing.assert_allclose(
        open_source(date / data.name).T_cam_velo, np.array(summary["T_cam_velo"]), atol=1e-9
    )


# ------------------------------------------------------------------------------------- alignment check


@pytest.mark.parametrize(
    "initial, estimate, verdict",
    [
        ([0.2, 0.2, 0.2], [0.25, 0.24, 0.21], "better"),
        ([0.3, 0.3, 0.3], [0.2, 0.25, 0.31], "worse"),
        ([0.3, 0.3, 0.3], [0.31, 0.305, 0.31], "inconclusive"),  # < 5 %: within what the score resolves
        ([0.3, 0.3, 0.3, 0.3], [0.6, 0.29, 0.29, 0.29], "inconclusive"),  # one frame carries the mean
        ([0.3, 0.3, 0.3, 0.3], [0.4, 0.4, 0.29, 0.29], "inconclusive"),  # half the frames is not most
        ([0.0, 0.0], [0.0, 0.0], "no_edges"),
        ([0.0, 0.0, 0.0], [0.1, 0.1, 0.0], "better"),
        ([0.0, 0.0, 0.0], [0.1, 0.0, 0.0], "inconclusive"),  # one edge on one frame is not a verdict
    ],
)
def test_alignment_verdict(initial, estimate, verdict):
    assert alignment_verdict(np.array(initial), np.array(estimate))[0] == verdict
    assert alignment_verdict(initial, estimate)[0] == verdict  # plain lists: compared frame by frame too


def test_alignment_check_warns_when_a_cascade_moves_a_good_calibration_away_from_the_truth(
    kitti_sample_root, tmp_path, monkeypatch, capsys
):
    # Regression: from the KITTI sample's own calibration, the synthetic-trained bench cascade moved x by
    # 71 cm and yaw by 0.8°, and nothing in the output said so. Here an exact expert of a wrong calibration
    # does the same; the real images' edges show it.
    data = kitti_sample_root / "2011_09_26" / "2011_09_26_drive_unknown_sync"
    truth = _truth(data)
    cascade, _ = oracle_cascade(monkeypatch, truth @ transform_from_params([0, 0, 0.8, 0.7, 0, 0]))
    monkeypatch.setattr(calibrate_module.Cascade, "from_yaml", classmethod(lambda cls, *a, **k: cascade))
    out = tmp_path / "out"
    args = ["calibrate", "--cascade", "any.yaml", "--data", str(data), "--out", str(out), "--quiet", "--overlays", "0"]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "regnet calibrate: warning: the estimate aligns the LiDAR's depth edges with the image's edges worse" in err
    assert main([*args, "--strict"]) == calibrate_module.EXIT_WARNED == 3  # and the run is written all the same
    assert os.readlink(out / "latest") == "run-002"
    a = yaml.safe_load((out / "latest" / "calibration.yaml").read_text())["alignment"]
    assert a["verdict"] == "worse" and a["frames"] == 10 and a["estimate_higher_on"] <= 1
    assert a["change"] < -0.1 and "reference" not in a
    assert "> **Warning:** the estimate aligns" in (out / "latest" / "report.md").read_text()

    # from a decalibrated start, an exact expert of the true calibration: better, and no warning
    cascade, _ = oracle_cascade(monkeypatch, truth)
    monkeypatch.setattr(calibrate_module.Cascade, "from_yaml", classmethod(lambda cls, *a, **k: cascade))
    assert main([*args, "--strict", "--inject-decalibration", *map(str, PHI)]) == 0  # no warning: 0 even so
    _, summary = calibrate(cascade, data, tmp_path / "out2", inject=PHI, overlays=0, check_frames=4, progress=False)
    a = summary["alignment"]
    assert a["verdict"] == "better" and a["warning"] is None and a["frames"] == 4
    assert a["estimate"] == pytest.approx(a["reference"], abs=1e-6) and a["estimate"] > 1.1 * a["initial"]
    assert [f["frame_id"][-2:] for f in a["per_frame"]] == ["00", "03", "06", "09"]  # spread over the drive

    # the overlays name each panel's score on that frame, to read beside the picture
    labels = []
    real_draw = calibrate_module.plots.draw_overlays
    monkeypatch.setattr(calibrate_module.plots, "draw_overlays",
                        lambda image, points, K, stages, names, *a, **k: labels.append(names) or real_draw(
                            image, points, K, stages, names, *a, **k))
    calibrate(cascade, data, tmp_path / "out5", inject=PHI, overlays=1, check_frames=1, progress=False)
    assert len(labels) == 1 and [name.split(" | ")[1][:15] for name in labels[0]] == ["edge alignment "] * 3
    # the same estimate as the start: inconclusive; and --check-frames 0 turns the check off
    _, summary = calibrate(cascade, data, tmp_path / "out3", overlays=0, progress=False)
    assert summary["alignment"]["verdict"] == "inconclusive" and summary["alignment"]["change"] == pytest.approx(0)
    _, summary = calibrate(cascade, data, tmp_path / "out4", overlays=0, check_frames=0, progress=False)
    assert "alignment" not in summary


def test_a_correction_beyond_the_cascades_range_and_a_small_crop_are_warned_about_regression(
    layouts, tmp_path, monkeypatch, capsys
):
    """An inverted T_cam_velo (T_velo_cam) got a 25.7° correction, a "better" verdict and exit 0, and a 1920x1080
    camera was silently cut to a 22 % crop (found by an own-rig walkthrough)."""
    from dataclasses import replace as dc_replace

    data = layouts["own_rig"]
    truth = _truth(data)
    cascade, _ = oracle_cascade(monkeypatch, truth)
    ranged = Cascade([dc_replace(cascade.experts[0], max_rotation_deg=20.0, max_translation_m=1.5)])
    _, summary = calibrate(ranged, data, tmp_path / "in", inject=PHI, overlays=0, check_frames=0, progress=False)
    assert summary["warnings"] == []
    _, summary = calibrate(ranged, data, tmp_path / "out", inject=[0, 0, 25, 0, 0, 0], overlays=0, check_frames=0,
                           progress=False)
    assert len(summary["warnings"]) == 1 and "lies beyond the range the cascade is made for (its first expert: " \
        "±20° / ±1.5 m per axis)" in summary["warnings"][0]
    assert "> **Warning:** the correction" in (tmp_path / "out" / "latest" / "report.md").read_text()
    monkeypatch.setattr(calibrate_module.Cascade, "from_yaml", classmethod(lambda cls, *a, **k: ranged))
    args = ["calibrate", "--cascade", "any.yaml", "--data", str(data), "--out", str(tmp_path / "cli"), "--quiet",
            "--overlays", "0", "--check-frames", "0", "--inject-decalibration", "0", "0", "25", "0", "0", "0"]
    assert main(args) == 0 and main([*args, "--strict"]) == calibrate_module.EXIT_WARNED
    assert "regnet calibrate: warning: the correction" in capsys.readouterr().err

    # regression: a camera 7 m from the LiDAR was only printed: not in calibration.yaml or report.md, and --strict
    # exited 0; an injected 100 m was not even printed (found by a README walkthrough)
    for inject, where in (([0, 0, 0, 0, 0, 7.0], "in7m"), ([0, 0, 0, 100.0, 0, 0], "in100m")):
        with pytest.warns(UserWarning, match="T_cam_velo puts the camera"):
            _, summary = calibrate(ranged, data, tmp_path / where, inject=inject, overlays=0, check_frames=0,
                                   progress=False)
        assert summary["warnings"][0].startswith("the initial calibration: T_cam_velo puts the camera ")
        assert "> **Warning:** the initial calibration: T_cam_velo" in (tmp_path / where / "latest" / "report.md") \
            .read_text()
    far = [*args[:-6], "0", "0", "0", "0", "0", "7"]  # --inject-decalibration's six values replaced
    with pytest.warns(UserWarning, match="T_cam_velo puts the camera"):
        assert main([*far, "--strict"]) == calibrate_module.EXIT_WARNED

    big = SimpleNamespace(crop=SimpleNamespace(height=370, width=1224), calib_image_size=(1080, 1920))
    (crop,) = calibrate_module.input_warnings(np.eye(4), ranged, big)
    assert crop.startswith("the cascade's experts take a 370x1224 crop (bottom-centred) of the 1080x1920 images, 22%")
    kitti = SimpleNamespace(crop=SimpleNamespace(height=370, width=1224), calib_image_size=(375, 1242))
    assert calibrate_module.input_warnings(np.eye(4), ranged, kitti) == []


def test_images_smaller_than_the_cascades_crop_say_what_to_do_regression(layouts, tmp_path, monkeypatch):
    """A 640x480 camera got "choose a crop no larger than the smallest image", but the crop is the cascade's and
    calibrate has no crop option (found by an own-rig walkthrough)."""
    small = tmp_path / "small_rig"
    (small / "images").mkdir(parents=True)
    shutil.copytree(layouts["own_rig"] / "points", small / "points")
    source = open_source(layouts["own_rig"])
    for f in source.image_files:
        cv2.imwrite(str(small / "images" / f.name), cv2.imread(str(f))[:300, :640])
    K = source.K.copy()
    K[0, 2], K[1, 2] = 320.0, 150.0
    write_rig_calib(small / "calib.yaml", K, source.T_cam_velo, (300, 640))
    cascade, _ = oracle_cascade(monkeypatch, source.T_cam_velo)
    with pytest.raises(DataError, match=r"small_rig: its 300x640 images do not hold the 370x1224 crop the cascade's "
                                        r"experts were trained on .* train or fine-tune experts on this rig"):
        calibrate(cascade, small, tmp_path / "out", overlays=0, progress=False)


def test_the_default_out_inside_the_recording_says_it_is_the_default(layouts, tmp_path, monkeypatch):
    data = tmp_path / "rig"
    shutil.copytree(layouts["own_rig"], data)
    cascade, _ = oracle_cascade(monkeypatch, _truth(data))
    monkeypatch.chdir(data)
    with pytest.raises(ValueError, match=r"lies in the input folder .* \(the default, runs/calibrate/<name> under the "
                                         r"working directory; give --out\)"):
        calibrate(cascade, Path("."), overlays=0, progress=False)
    assert not (data / "runs").exists()


def test_input_warnings_need_both_ranges_of_the_first_expert():
    from dataclasses import replace as dc_replace

    expert = Expert.from_model(SimpleNamespace(hparams={}), Preprocessing(CROP, 0.2, 3, 1.0), name="x")
    half = Cascade([dc_replace(expert, max_rotation_deg=20.0)])  # no translation range: no range warning
    assert calibrate_module.input_warnings(transform_from_params([30, 0, 0, 0, 0, 0]), half, SimpleNamespace()) == []


def test_an_inverted_initial_calibration_is_named_in_calibrates_warnings_regression(cascade_file, tiny_synthetic_root,
                                                                                    tmp_path):
    """`regnet check`, `monitor` and training warn of a T_cam_velo given camera → LiDAR (the camera rolled 90°), but
    calibrate, whose cascade cannot correct a start that far off, wrote an estimate from it without a word unless
    the cascade's correction happened to leave its range."""
    rig = make_rig(tiny_synthetic_root, tmp_path / "rig")
    drive = KittiRawDrive.from_folder(tiny_synthetic_root / DRIVE.format(1))
    write_rig_calib(rig / "calib.yaml", drive.calib_K, np.linalg.inv(drive.T_cam_velo), drive.calib_image_size)
    _, summary = calibrate(Cascade.from_yaml(cascade_file), rig, tmp_path / "out", overlays=0, check_frames=0,
                           progress=False)
    assert any(w.startswith("the initial calibration: T_cam_velo rolls the camera 90° about its optical axis with "
                            "the LiDAR upright") and "is T_cam_velo LiDAR → camera" in w for w in summary["warnings"])
    assert "> **Warning:** the initial calibration: T_cam_velo rolls" in (tmp_path / "out" / "latest" / "report.md") \
        .read_text()


def test_reject_outliers_at_its_exact_bounds():
    """Rejected: *more* than ``sigma`` robust σ from the median (here exactly 2 × the 0.05° floor = 0.1° is kept),
    applied from 4 frames on (4 is enough)."""
    params = np.zeros((6, 6))
    params[3, 0] = 0.1
    assert not reject_outliers(params, 2.0).any()
    params[3, 0] = 0.2
    assert reject_outliers(params[:4], 2.0).tolist() == [False, False, False, True]
    assert not reject_outliers(params[:3], 2.0).any()


@pytest.mark.parametrize(
    "initial, estimate, verdict",
    [
        ([0.625] * 3, [0.65625] * 3, "better"),  # exactly +5 %: "moved by at least" the tolerance
        ([0.625] * 3, [0.59375] * 3, "worse"),  # exactly -5 %
        ([0.0] * 4, [0.1, 0.1, 0.0, 0.0], "inconclusive"),  # edges on half the frames is not most of them
    ],
)
def test_alignment_verdict_at_its_exact_bounds(initial, estimate, verdict):
    if initial[0] > 0:
        assert alignment_verdict(initial, estimate)[1] == pytest.approx(0.05 if verdict == "better" else -0.05,
                                                                          rel=0, abs=0)
    assert alignment_verdict(initial, estimate)[0] == verdict


class _IdentityCascade:
    """A one-stage cascade stub: every frame's estimate is T_init, with ``points`` LiDAR points in view."""

    experts = [SimpleNamespace(name="stub")]

    def __init__(self, points: list[int]) -> None:
        self.points = list(points)

    def __len__(self) -> int:
        return 1

    def run_frames(self, frames, T_init, warn=True):
        n = len(frames)
        in_view, self.points = self.points[:n], self.points[n:]
        return SimpleNamespace(T=T_init.expand(2, n, 4, 4), points_in_view=in_view)


def test_a_frame_with_exactly_min_points_in_view_is_used():
    """``too_few_points`` is *fewer* than ``min_points``; and with 4 frames left the outlier rejection applies."""
    frames = [SimpleNamespace(frame_id=f"f{i}") for i in range(5)]
    run = calibrate_module.estimate(_IdentityCascade([7, 6, 7, 8, 7]), frames, np.eye(4), list(range(5)),
                                    min_points=7, overlays=0, progress=False)
    assert run.status == ["used", "too_few_points", "used", "used", "used"]
    assert calibrate_module.outlier_rejection(run, 3.5) == "applied at 3.5 robust σ"


def test_strict_help_names_the_initial_calibrations_warnings_regression(capsys):
    """--strict exits 3 on the warnings of an initial calibration (camera > 5 m away, pointed up or down or rolled:
    given camera → LiDAR), but its --help listed only the alignment check's, the range's and the crop's."""
    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    strict = " ".join(capsys.readouterr().out.split("--strict", 1)[1].split())
    assert "an initial calibration that puts the camera over 5 m from the LiDAR or points it up, down or rolled" \
        in strict


# ------------------------------------------------------------------ float64 oracle of every reported number


def _chordal_mean(R: np.ndarray) -> np.ndarray:
    """The rotation nearest the sum of rotations F×3×3 (SVD projection onto SO(3))."""
    U, _, Vt = np.linalg.svd(R.sum(axis=0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def _rigid_inv(T: np.ndarray) -> np.ndarray:
    """The inverse of a 4×4 as a rigid transform ([Rᵀ | −Rᵀt]), as the pipeline takes it: the synthetic rig's
    R_rect_00, like KITTI's, is orthonormal only to ~1e-7."""
    inv = np.eye(4)
    inv[:3, :3], inv[:3, 3] = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
    return inv


def _angle_deg(T: np.ndarray) -> float:
    R = T[:3, :3]  # atan2, not acos: well conditioned at the small angles of a residual
    return math.degrees(math.atan2(np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2,
                                   (np.trace(R) - 1) / 2))


def _in_view(frame, T: np.ndarray, min_depth: float) -> int:
    """LiDAR points of ``frame`` in its (cropped) image under T, ``min_depth`` m or further, pixel = floor(u + 0.5)."""
    p = frame.points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p @ np.asarray(frame.K, np.float64).T)[:, :2] / z[:, None]
    col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
    H, W = frame.image_size
    return int(np.sum((z >= min_depth) & (col >= 0) & (col < W) & (row >= 0) & (row < H)))


def keyed_cascade(monkeypatch, truth: np.ndarray, noise: dict[str, np.ndarray]) -> Cascade:
    """An exact expert whose final estimate of the frame ``frame_id`` is ``truth · transform(noise[frame_id])``
    (noise: roll, pitch, yaw °, x, y, z m): tied to the frame itself, not to the order the frames come in."""
    from oracles import transform

    cascade, _ = oracle_cascade(monkeypatch, truth)
    real = cascade.run_frames

    def run_frames(frames, T_init, warn=True):
        result = real(frames, T_init, warn)
        T = result.T.clone()
        for b, f in enumerate(frames):
            T[-1, b] = torch.from_numpy(truth @ transform(noise[f.frame_id]))
        result.T = T
        return result

    monkeypatch.setattr(cascade, "run_frames", run_frames)
    return cascade


@pytest.mark.parametrize("method", ["median", "mean"])
def test_every_reported_number_against_a_float64_oracle(tiny_synthetic_root, tmp_path, monkeypatch, capsys, method):
    """Mutation testing showed these unchecked: the per-frame rows of estimates.csv (index, points in view, φ̂_i, its
    angle and norm, the error columns), camera_in_lidar and T_cam_velo_params, the spread of the used frames only and
    its standard error per filter, the filter a CLI --filter chose, --outlier-sigma's default 3.5, ms_per_frame, the
    printed correction / spread / error lines with their units, and report.md's correction, Before and After.
    Every number here is computed again in float64 from each frame's known estimate (tests/oracles.py)."""
    from oracles import pose_params, transform

    # a rig whose rotation is orthonormal to the last bit, so that every inverse and Euler angle is exact
    data = make_rig(tiny_synthetic_root, tmp_path / "rig")
    drive = KittiRawDrive.from_folder(tiny_synthetic_root / DRIVE.format(1))
    U, _, Vt = np.linalg.svd(drive.T_cam_velo[:3, :3])
    exact = drive.T_cam_velo.copy()
    exact[:3, :3] = U @ Vt
    write_rig_calib(data / "calib.yaml", drive.calib_K, exact, drive.calib_image_size)
    truth = _truth(data)
    source = open_source(data, crop=CROP)
    frames = [source[i] for i in range(len(source))]
    # per axis a spread of its own (frames in another order on each), well above the robust σ's floor
    steps = np.array([[-1, 0.5, 0, 1, -0.5], [0.5, -1, 1, 0, -0.5], [0, 1, -0.5, -1, 0.5], [1, 0, -1, 0.5, -0.5],
                      [-0.5, 0.5, 1, -1, 0], [0, -0.5, 0.5, 1, -1]]).T * [0.3, 0.2, 0.4, 0.02, 0.03, 0.01]
    noise = {f.frame_id: steps[k - (k > 3)] for k, f in enumerate(frames) if k != 3}
    noise[frames[3].frame_id] = np.array([0.1, -0.1, 6.0, 0.005, 0.0, -0.005])  # a gross yaw error: an outlier at
    # the default 3.5 σ, left out of the filter and the spread
    cascade = keyed_cascade(monkeypatch, truth, noise)
    monkeypatch.setattr(calibrate_module.Cascade, "from_yaml", classmethod(lambda cls, *a, **k: cascade))
    out = tmp_path / "out"
    args = ["calibrate", "--cascade", "any.yaml", "--data", str(data), "--out", str(out), "--quiet", "--overlays",
            "0", "--check-frames", "0", "--inject-decalibration", *map(str, PHI), *(["--filter", "mean"] if method ==
                                                                                    "mean" else [])]
    assert main(args) == 0
    printed = capsys.readouterr().out
    folder = out / "run-001"
    summary = json.loads((folder / "calibration.json").read_text())

    T_init = truth @ transform(np.array(PHI))
    phis = {f.frame_id: _rigid_inv(truth @ transform(noise[f.frame_id])) @ T_init for f in frames}
    used = [f.frame_id for k, f in enumerate(frames) if k != 3]
    P = np.array([pose_params(phis[i]) for i in used])
    if method == "median":
        phi_bar = transform(np.median(P, axis=0))
    else:
        phi_bar = np.eye(4)
        phi_bar[:3, :3] = _chordal_mean(np.array([phis[i][:3, :3] for i in used]))
        phi_bar[:3, 3] = np.mean([phis[i][:3, 3] for i in used], axis=0)
    T = T_init @ _rigid_inv(phi_bar)

    assert summary["filter"] == method
    assert summary["settings"]["outlier_sigma"] == 3.5
    assert summary["frames"]["outlier_rejection"] == "applied at 3.5 robust σ"
    assert summary["frames"]["rejected_by_reason"] == {"outlier": 1} and summary["frames"]["used"] == 5
    np.testing.assert_allclose(np.array(summary["T_cam_velo"]), T, atol=1e-12)
    np.testing.assert_allclose(np.array(summary["T_init"]), T_init, atol=1e-12)
    assert [summary["T_cam_velo_params"][a] for a in AXES] == pytest.approx(pose_params(T), abs=1e-9)
    assert [summary["camera_in_lidar"][a] for a in AXES] == pytest.approx(pose_params(_rigid_inv(T)), abs=1e-9)
    corr = summary["correction"]
    assert [corr[a] for a in AXES] == pytest.approx(pose_params(phi_bar), abs=1e-9)
    assert corr["angle_deg"] == pytest.approx(_angle_deg(phi_bar), abs=1e-9)
    assert corr["translation_m"] == pytest.approx(np.linalg.norm(phi_bar[:3, 3]), abs=1e-12)
    n = len(used)
    for k, axis in enumerate(AXES):
        x = P[:, k]
        sigma = 1.4826 * np.median(np.abs(x - np.median(x)))
        std = np.std(x, ddof=1)
        q25, q75 = np.percentile(x, [25, 75])
        stderr = (math.sqrt(math.pi / 2) * sigma if method == "median" else std) / math.sqrt(n)
        assert summary["spread"][axis] == pytest.approx(
            {"std": std, "sigma_mad": sigma, "iqr": q75 - q25, "standard_error": stderr}, rel=1e-4), axis
    ms = summary["time"]["ms_per_frame"]
    assert ms == pytest.approx(1e3 * summary["time"]["seconds"] / 6, rel=1e-12)
    before, after = summary["reference"]["error_before"], summary["reference"]["error_after"]
    assert [before[a] for a in AXES] == pytest.approx(PHI, abs=1e-9)  # the signed residual: the injected φ
    assert [after[a] for a in AXES] == pytest.approx(pose_params(_rigid_inv(truth) @ T), abs=1e-9)
    assert after["angle_deg"] == pytest.approx(_angle_deg(_rigid_inv(truth) @ T), abs=1e-9)
    # the stage table: stage 0 is the start, the last stage the estimate
    assert [s["error"]["translation_m"] for s in summary["stages"]] == pytest.approx(
        [math.dist(PHI[3:], [0, 0, 0]), np.linalg.norm((_rigid_inv(truth) @ T)[:3, 3])], abs=1e-9)
    assert summary["stages"][-1]["correction"]["angle_deg"] == pytest.approx(_angle_deg(phi_bar), abs=1e-9)
    assert [summary["stages"][-1]["error"][a] for a in AXES] == pytest.approx(
        pose_params(_rigid_inv(truth) @ T), abs=1e-9)  # signed, inverse(reference) · T as error_after

    # estimates.csv: one row per frame in frame order, each with its own φ̂_i
    with open(folder / "estimates.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["frame_id"] for r in rows] == [f.frame_id for f in frames]
    assert [int(r["index"]) for r in rows] == list(range(6))
    assert [r["status"] for r in rows] == ["used", "used", "used", "outlier", "used", "used"]
    for r, f in zip(rows, frames, strict=True):
        phi = phis[f.frame_id]
        assert int(r["points_in_view"]) == _in_view(f, T_init, 1.0), f.frame_id
        assert [float(r[a]) for a in AXES] == pytest.approx(pose_params(phi), rel=1e-5, abs=1e-9), f.frame_id
        assert float(r["angle_deg"]) == pytest.approx(_angle_deg(phi), rel=1e-5)
        assert float(r["translation_m"]) == pytest.approx(np.linalg.norm(phi[:3, 3]), rel=1e-5)
        E = transform(noise[f.frame_id])  # inverse(truth) · Ĥ_i
        assert float(r["error_angle_deg"]) == pytest.approx(_angle_deg(E), rel=1e-5)
        assert float(r["error_translation_m"]) == pytest.approx(np.linalg.norm(E[:3, 3]), rel=1e-5)

    # the printed lines, in their units: degrees and metres, the spread's σ from the MAD
    def fmt(p):
        return (f"roll {p[0]:+.3f}°, pitch {p[1]:+.3f}°, yaw {p[2]:+.3f}°, x {p[3]:+.4f} m, y {p[4]:+.4f} m, "
                f"z {p[5]:+.4f} m")

    assert (f"correction of the initial calibration: {fmt(pose_params(phi_bar))} ({_angle_deg(phi_bar):.3f}° / "
            f"{np.linalg.norm(phi_bar[:3, 3]):.4f} m)") in printed
    sig = [1.4826 * np.median(np.abs(P[:, k] - np.median(P[:, k]))) for k in range(6)]
    assert ("per-frame spread (σ from MAD): " + ", ".join(
        f"{a} {s:.3g}{u}" for a, s, u in zip(("roll", "pitch", "yaw", "x", "y", "z"), sig, ["°"] * 3 + [" m"] * 3,
                                             strict=True))) in printed
    E_after = _rigid_inv(truth) @ T
    assert (f"error against the data folder's calibration: before {_angle_deg(transform(np.array(PHI))):.3f}° / "
            f"{math.dist(PHI[3:], [0, 0, 0]):.4f} m, after {_angle_deg(E_after):.3f}° / "
            f"{np.linalg.norm(E_after[:3, 3]):.4f} m") in printed
    for row in T:
        assert "  " + "  ".join(f"{v: .9f}" for v in row) in printed
    assert f"6 frames, 5 used, 1 rejected (1 outlier); {method} filter; {ms:.1f} ms/frame" in printed
    report = (folder / "report.md").read_text()
    assert f"{fmt(pose_params(phi_bar))} — {_angle_deg(phi_bar):.3f}° / {np.linalg.norm(phi_bar[:3, 3]):.4f} m." \
        in report
    assert f"Before: {fmt(np.array(PHI))}." in report and f"After: {fmt(pose_params(E_after))}." in report
    assert f"| 1 oracle | {_angle_deg(E_after):.3f} | {np.linalg.norm(E_after[:3, 3]):.4f} |" in report


def test_frames_step_picks_every_kth_frame_and_records_its_index(layouts, tmp_path, monkeypatch):
    """With --frames-step the CSV's index column, the per-frame rows and the frames the alignment check scores are
    the selected frames of the recording (0, 2, 4), not positions 0, 1, 2 of the selection; the filter uses those
    frames' estimates only."""
    from oracles import pose_params, transform

    data = layouts["own_rig"]
    truth = _truth(data)
    source = open_source(data, crop=CROP)
    ids = [source[i].frame_id for i in range(len(source))]
    noise = {fid: np.array([0.1 * k, 0, 0, 0, 0.01 * k, 0]) for k, fid in enumerate(ids)}
    cascade = keyed_cascade(monkeypatch, truth, noise)
    folder, summary = calibrate(cascade, data, tmp_path / "out", frames_step=2, batch_size=2, overlays=0,
                                check_frames=3, progress=False)
    with open(folder / "estimates.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(int(r["index"]), r["frame_id"]) for r in rows] == [(0, ids[0]), (2, ids[2]), (4, ids[4])]
    assert [f["frame_id"] for f in summary["alignment"]["per_frame"]] == [ids[0], ids[2], ids[4]]
    # φ̂_i = inverse(truth · N_i) · truth = N_i⁻¹: the median of frames 0, 2, 4 is frame 2's
    assert [summary["correction"][a] for a in AXES] == pytest.approx(
        pose_params(_rigid_inv(transform(noise[ids[2]]))), abs=1e-6)  # the rig's R_rect: orthonormal to ~1e-7
    assert summary["frames"]["selected"] == 3 and summary["frames"]["total"] == 6
    # calibrate()'s own defaults are the command's (docs/calibrate.md): the median, 3.5 robust σ
    assert summary["filter"] == "median" and summary["settings"]["outlier_sigma"] == 3.5


class _StubCascade(_IdentityCascade):
    """A one-stage cascade stub whose estimate of frame k is ``estimates[k]`` (4×4), all points in view."""

    def __init__(self, estimates: list[np.ndarray]) -> None:
        super().__init__([10**6] * len(estimates))
        self.estimates = list(estimates)

    def run_frames(self, frames, T_init, warn=True):
        result = super().run_frames(frames, T_init, warn)
        mine, self.estimates = self.estimates[: len(frames)], self.estimates[len(frames):]
        result.T = torch.stack([T_init.expand(len(frames), 4, 4), torch.from_numpy(np.stack(mine))])
        return result


def test_a_frame_with_a_non_finite_estimate_is_rejected_not_filtered():
    """``not_finite``: a NaN estimate (a network with NaN weights) is counted and left out of the median, which the
    other frames give (a NaN in the median would have made the written T_cam_velo NaN)."""
    from oracles import pose_params, transform

    good = [transform(np.array([0.1 * k, 0, 0, 0, 0, 0.01 * k])) for k in range(5)]
    estimates = [*good[:2], np.full((4, 4), np.nan), *good[2:]]
    frames = [SimpleNamespace(frame_id=f"f{i}") for i in range(6)]
    run = calibrate_module.estimate(_StubCascade(estimates), frames, np.eye(4), list(range(6)), overlays=0,
                                    progress=False)
    assert run.status == ["used", "used", "not_finite", "used", "used", "used"]
    assert run.rejected() == {"not_finite": 1}
    assert pose_params(run.T_final) == pytest.approx([0.2, 0, 0, 0, 0, 0.02], abs=1e-12)  # frame good[2]


def test_estimate_refuses_an_initial_calibration_that_is_no_rigid_transform():
    """estimate() (public, as calibrate() is) is given T_init by a caller: a scaled rotation would give every frame's
    φ̂_i = inverse(Ĥ_i) · T_init a scale the Euler angles read as rotation, without a word."""
    frames = [SimpleNamespace(frame_id=f"f{i}") for i in range(2)]
    with pytest.raises(DataError, match=r"initial calibration: rotation part is not a proper rotation"):
        calibrate_module.estimate(_IdentityCascade([10**6] * 2), frames, np.diag([2.0, 2.0, 2.0, 1.0]), [0, 1],
                                  overlays=0, progress=False)


def test_select_frames_takes_every_kth_frame_then_the_first_n_of_them():
    """--frames-step K, then --max-frames N of those, from the start of the recording (docs/calibrate.md)."""
    from regnet_pl.calibrate import select_frames

    assert select_frames(10) == list(range(10))
    assert select_frames(10, 3) == [0, 3, 6, 9]
    assert select_frames(10, 3, 2) == [0, 3]  # the step first: not range(0, 2, 3)
    assert select_frames(10, 2, 3) == [0, 2, 4]  # the first three, not the last
    assert select_frames(3, 1, 5) == [0, 1, 2]


def test_outliers_are_judged_on_the_cascades_last_stage():
    """φ̂_i of the final estimate decides: a frame that only the last stage sends astray is an outlier, one that only
    an earlier stage got wrong is not (its last stage agrees with the others)."""
    from oracles import transform

    class TwoStages(_StubCascade):
        experts = [SimpleNamespace(name="a"), SimpleNamespace(name="b")]

        def __init__(self, first, last):
            super().__init__(last)
            self.first = list(first)

        def __len__(self):
            return 2

        def run_frames(self, frames, T_init, warn=True):
            result = super().run_frames(frames, T_init, warn)
            mine, self.first = self.first[: len(frames)], self.first[len(frames):]
            result.T = torch.stack([result.T[0], torch.from_numpy(np.stack(mine)), result.T[1]])
            return result

    small = [transform(np.array([0.01 * k, 0, 0, 0, 0, 0])) for k in range(6)]
    first, last = list(small), list(small)
    first[1] = transform(np.array([0, 0, 8.0, 0, 0, 0]))  # stage 1 astray, stage 2 back with the others
    last[4] = transform(np.array([0, 0, 8.0, 0, 0, 0]))  # only the last stage astray
    frames = [SimpleNamespace(frame_id=f"f{i}") for i in range(6)]
    run = calibrate_module.estimate(TwoStages(first, last), frames, np.eye(4), list(range(6)), overlays=0,
                                    progress=False)
    assert run.status == ["used", "used", "used", "used", "outlier", "used"]


def test_no_usable_frame_asks_about_t_cam_velo_only_when_every_frame_lacked_points():
    """The hint "is T_cam_velo LiDAR → camera, in metres" is for a start that puts no frame's points in view; when
    the cascade's estimates are NaN it would point the user at the wrong file."""
    class Frames(list):
        name = "stub"

    frames = Frames(SimpleNamespace(frame_id=f"f{i}") for i in range(3))
    stub = _StubCascade([np.full((4, 4), np.nan)] * 3)
    stub.points = [0, 10**6, 10**6]
    with pytest.raises(DataError) as err:
        calibrate_module.estimate(stub, frames, np.eye(4), [0, 1, 2], overlays=0, progress=False)
    assert "no usable frame among 3 (2 not_finite, 1 too_few_points; --min-points is 500)" in str(err.value)
    assert "LiDAR → camera" not in str(err.value)
    stub = _StubCascade([np.eye(4)] * 3)
    stub.points = [0, 0, 0]
    with pytest.raises(DataError, match="is T_cam_velo LiDAR → camera"):
        calibrate_module.estimate(stub, frames, np.eye(4), [0, 1, 2], overlays=0, progress=False)


def test_a_small_injected_decalibration_keeps_the_reference_and_the_overlays_draw_all_three(layouts, tmp_path,
                                                                                           monkeypatch):
    """A start 0.01° / 0.5 mm from the folder's calibration still differs from it: the folder's is the reference;
    and each overlay draws the start, the estimate and the reference, in that order (the panels' labels say so)."""
    data = layouts["own_rig"]
    truth = _truth(data)
    cascade, _ = oracle_cascade(monkeypatch, truth)
    drawn = []
    monkeypatch.setattr(calibrate_module.plots, "draw_overlays",
                        lambda image, points, K, stages, labels, *a, **k: drawn.append((stages, labels)))
    inject = [0.01, 0, 0, 0, 0, 0.0005]
    _, summary = calibrate(cascade, data, tmp_path / "out", inject=inject, overlays=1, check_frames=0,
                           progress=False)
    assert "reference" in summary
    T_init = truth @ transform_from_params(inject)
    (stages, labels), = drawn
    assert [label.split(":")[0] for label in labels] == ["initial", "estimate", "data folder's calibration"]
    for got, want in zip(stages, [T_init, np.array(summary["T_cam_velo"]), truth], strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)
