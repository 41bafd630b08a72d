"""Oracles of ``regnet calibrate`` that a second round of mutation testing found missing: the argument checks and
their messages, frame selection and outlier rejection at their edges, the files a run writes (names, modes, the
hidden assembly folder, ``latest``), what is refused as ``--out``, the records' fields, warnings, exit codes and the
command line. Fast: no trained expert; the cascade finds no decalibration (φ̂ = I) or is a stub."""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import shlex
import shutil
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
import yaml

import regnet_pl.calibrate as calibrate_module
from regnet_pl.calibrate import (
    calibrate,
    check_out_dir,
    check_ros_frames,
    estimate,
    publish,
    read_calibration,
    reject_outliers,
    select_frames,
    transform_from_params,
)
from regnet_pl.cascade import Cascade, Expert, Preprocessing
from regnet_pl.cli import main
from regnet_pl.data.frame import DataError
from regnet_pl.data.kitti import KittiRawDrive
from regnet_pl.data.rig import open_source, write_rig_calib

DRIVE = "2011_09_26/2011_09_26_drive_{:04d}_sync"
CROP = (370, 1224)
PREPROCESSING = Preprocessing(CROP, 0.2, 3, 1.0)


class _Still:
    """An expert's model that finds no decalibration: φ̂ = I, so every stage's estimate is its start."""

    hparams = {
        "max_rotation_deg": 20.0,
        "max_translation_m": 1.5,
        "representation": "dual_quaternion",
        "input_size": PREPROCESSING.network_size(CROP),
    }

    def predict_phi(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        return torch.eye(4, dtype=torch.float64).expand(len(image), 4, 4).clone()


def still_cascade() -> Cascade:
    return Cascade([Expert.from_model(_Still(), PREPROCESSING, name="still")])


@pytest.fixture(scope="module")
def rig(tiny_synthetic_root, tmp_path_factory) -> Path:
    """An own-rig folder of the 6 frames of both tiny synthetic drives, with the synthetic rig's calibration."""
    dest = tmp_path_factory.mktemp("oracle_rig") / "rig"
    (dest / "images").mkdir(parents=True)
    (dest / "points").mkdir()
    k = 0
    for d in (1, 2):
        drive = tiny_synthetic_root / DRIVE.format(d)
        for img in sorted((drive / "image_02" / "data").glob("*.png")):
            shutil.copy(img, dest / "images" / f"{k:06d}.png")
            shutil.copy(drive / "velodyne_points" / "data" / f"{img.stem}.bin", dest / "points" / f"{k:06d}.bin")
            k += 1
    drive = KittiRawDrive.from_folder(tiny_synthetic_root / DRIVE.format(1))
    write_rig_calib(dest / "calib.yaml", drive.calib_K, drive.T_cam_velo, drive.calib_image_size)
    return dest


@pytest.fixture()
def use_cascade(monkeypatch):
    """``regnet calibrate --cascade any.yaml`` runs the given cascade."""

    def use(cascade: Cascade) -> None:
        monkeypatch.setattr(calibrate_module.Cascade, "from_yaml", classmethod(lambda cls, *a, **k: cascade))

    return use


def _options(rig: Path, out: Path, *extra: str) -> list[str]:
    """``regnet calibrate``'s options for the cascade of :func:`use_cascade` on ``rig``, into ``out``."""
    return ["--cascade", "any.yaml", "--data", str(rig), "--out", str(out), *extra]


# ------------------------------------------------------------------------------------------- stubs


class _Frames(list):
    """A frame source of stub frames ``f0, f1, …``."""

    name = "stub"


def _frames(n: int) -> _Frames:
    return _Frames(SimpleNamespace(frame_id=f"f{i}") for i in range(n))


class _Stub:
    """A one-stage cascade stub: frame ``fk``'s estimate is ``estimates[k]`` (default its start), with ``points[k]``
    LiDAR points in view (default plenty); keyed by the frame, not by the order of the calls."""

    experts = [SimpleNamespace(name="stub")]

    def __init__(
        self, n: int, estimates: dict[int, np.ndarray] | None = None, points: dict[int, int] | None = None
    ) -> None:
        self.estimates, self.points, self.seen = estimates or {}, points or {}, []

    def __len__(self) -> int:
        return 1

    def run_frames(self, frames, T_init, warn=True):
        ks = [int(f.frame_id[1:]) for f in frames]
        self.seen.append(ks)
        last = [torch.from_numpy(self.estimates[k]) if k in self.estimates else T_init for k in ks]
        return SimpleNamespace(
            T=torch.stack([T_init.expand(len(ks), 4, 4), torch.stack(last)]),
            points_in_view=[self.points.get(k, 10**6) for k in ks],
        )


def _yaw(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _run(n: int, **kwargs) -> calibrate_module.CalibrationRun:
    stub = _Stub(n, kwargs.pop("estimates", None), kwargs.pop("points", None))
    return estimate(stub, _frames(n), np.eye(4), list(range(n)), progress=False, **{"overlays": 0, **kwargs})


# ---------------------------------------------------------------------------------- argument checks


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"method": "max"}, ValueError, "--filter must be one of ('median', 'mean'), got 'max'"),
        ({"outlier_sigma": math.inf}, ValueError, "--outlier-sigma must be a number >= 0 (0 = off), got inf"),
        ({"batch_size": 0}, ValueError, "--batch-size must be >= 1, got 0"),
        ({"indices": []}, DataError, "stub: no frames selected"),
    ],
)
def test_estimate_refuses_bad_arguments_naming_the_option(kwargs, error, message):
    """Each refusal names the command's option; an infinite σ would have turned the rejection off silently, and no
    frame at all is said as such, not as "no usable frame among 0"."""
    indices = kwargs.pop("indices", [0, 1])
    with pytest.raises(error) as caught:
        estimate(_Stub(2), _frames(2), np.eye(4), indices, overlays=0, progress=False, **kwargs)
    assert str(caught.value) == message


def test_min_points_zero_keeps_frames_without_a_point_in_view():
    """--min-points 0 is allowed (>= 0): a frame with no point in view is then used, not refused or rejected."""
    run = _run(3, points={1: 0}, min_points=0)
    assert run.status == ["used"] * 3


@pytest.mark.parametrize(
    "step, max_frames, message",
    [
        (0, None, "--frames-step must be >= 1, got 0"),
        (-2, None, "--frames-step must be >= 1, got -2"),
        (1, 0, "--max-frames must be >= 1, got 0"),
        (2, -1, "--max-frames must be >= 1, got -1"),
    ],
)
def test_select_frames_refuses_a_step_or_count_below_one(step, max_frames, message):
    with pytest.raises(ValueError) as caught:
        select_frames(10, step, max_frames)
    assert str(caught.value) == message
    assert select_frames(10, 1, 1) == [0]  # the smallest of each is allowed


@pytest.mark.parametrize(
    "frames",
    [("a", "b", "c"), ("a",), ("2cam", "velodyne"), ("cam-1", "velodyne"), ("cam", "velo dyne"), ("", "velodyne")],
)
def test_check_ros_frames_refuses_what_is_no_pair_of_tf_frame_names(frames):
    with pytest.raises(ValueError, match=r"^--ros-frames: "):
        check_ros_frames(frames)


def test_check_ros_frames_takes_names_with_slashes_digits_and_underscores():
    assert check_ros_frames(["rig/cam2_optical", "base/velodyne_64"]) == ("rig/cam2_optical", "base/velodyne_64")
    assert check_ros_frames(("_c", "L1")) == ("_c", "L1")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"check_frames": -1}, "--check-frames must be >= 0 (0 = off), got -1"),
        ({"ros_frames": ("cam2_optical", "2velodyne")}, "--ros-frames: '2velodyne' is not a ROS frame name"),
    ],
)
def test_bad_options_are_refused_before_the_cascade_runs(rig, tmp_path, monkeypatch, kwargs, message):
    """Refused before the run, not after every frame went through the cascade (and before --out is made)."""
    cascade = still_cascade()
    monkeypatch.setattr(cascade, "run_frames", lambda *a, **k: pytest.fail("the cascade ran"))
    with pytest.raises(ValueError) as caught:
        calibrate(cascade, rig, tmp_path / "out", overlays=0, progress=False, **kwargs)
    assert str(caught.value).startswith(message)
    assert not (tmp_path / "out").exists()


def test_transform_from_params_takes_plus_minus_180_degrees_and_any_translation():
    """[-180, 180] closed for the angles only: a 200 m translation is no angle (the check reads values[:3])."""
    from oracles import transform

    for values in ([180.0, 0, -180.0, 0, 0, 0], [0, 0, 0, 200.0, -300.0, 0], [-180.0, 90.0, 180.0, 1, 2, 3]):
        np.testing.assert_allclose(transform_from_params(values), transform(np.array(values, float)), atol=1e-12)
    with pytest.raises(ValueError, match=r"needs 6 values .* got 7"):
        transform_from_params([0.0] * 7)
    with pytest.raises(ValueError, match=r"degrees in \[-180, 180\], got \[0.0, 180.5, 0.0\]"):
        transform_from_params([0.0, 180.5, 0.0, 0.0, 0.0, 0.0])


# -------------------------------------------------------------------------- frame selection, outliers


def test_a_frame_without_points_keeps_its_reason_whatever_its_estimate():
    """too_few_points is decided first: such a frame's estimate (NaN, or 8° off) makes it neither not_finite nor an
    outlier, and takes no part in judging the others."""
    small = {k: _yaw(0.01 * k) for k in range(6)}
    run = _run(6, estimates={**small, 4: _yaw(8.0)}, points={4: 0})
    assert run.status == ["used", "used", "used", "used", "too_few_points", "used"]
    run = _run(6, estimates={**small, 2: np.full((4, 4), np.nan)}, points={2: 0})
    assert run.status == ["used", "used", "too_few_points", "used", "used", "used"]
    assert run.rejected() == {"too_few_points": 1}


def test_outlier_rejection_counts_the_frames_it_judged_outliers_included():
    """With 4 frames judged and 1 rejected the rejection *was* applied (3 left after it); too_few_points frames are
    not judged, so 2 of 5 leave too few."""
    estimates = {0: _yaw(0.0), 1: _yaw(0.01), 2: _yaw(0.02), 3: _yaw(8.0)}
    run = _run(4, estimates=estimates)
    assert run.status == ["used", "used", "used", "outlier"]
    assert calibrate_module.outlier_rejection(run, 3.5) == "applied at 3.5 robust σ"
    run = _run(5, estimates={**estimates, 4: _yaw(0.03)}, points={0: 0, 1: 0})
    assert calibrate_module.outlier_rejection(run, 3.5) == "not applied (3 frames left for it, fewer than 4)"
    assert calibrate_module.outlier_rejection(run, 0.0) == "off (outlier_sigma 0)"


def test_reject_outliers_floors_the_translations_robust_sigma_at_5_mm():
    """The floor is 5 mm on x, y, z (and 0.05° on the angles): at 3.5 σ a frame 18 mm off an identical cluster is
    rejected, one 17 mm off is kept, on every translation axis."""
    for axis in (3, 4, 5):
        params = np.zeros((6, 6))
        params[2, axis] = 0.017
        assert not reject_outliers(params, 3.5).any()
        params[2, axis] = -0.018
        assert reject_outliers(params, 3.5).tolist() == [False, False, True, False, False, False]


def test_reject_outliers_judges_against_the_median_not_the_mean():
    """Five identical frames and one 1° off: about the median (0, σ floored at 0.05°) it lies 20 σ out; about the
    mean (1/6°) it would lie only 3.4 of the MAD's σ (0.247°) out, and be kept."""
    params = np.zeros((6, 6))
    params[5, 1] = 1.0  # pitch, degrees
    assert reject_outliers(params, 3.5).tolist() == [False] * 5 + [True]
    deviation = np.abs(params[:, 1] - params[:, 1].mean())
    assert deviation[5] < 3.5 * 1.4826 * np.median(deviation)  # what the mean would have judged


@pytest.mark.parametrize(
    "overlays, picks", [(1, [0]), (2, [0, 4]), (3, [0, 2, 4]), (5, [0, 1, 2, 3, 4]), (9, [0, 1, 2, 3, 4])]
)
def test_overlay_frames_are_spread_from_the_first_to_the_last(overlays, picks):
    run = _run(5, overlays=overlays)
    assert sorted(run.overlay_frames) == picks
    assert [run.overlay_frames[j].frame_id for j in picks] == [f"f{j}" for j in picks]


@pytest.mark.parametrize("batch_size", [1, 2, 3, 5, 8])
def test_every_frame_goes_through_the_cascade_once_in_order_whatever_the_batch_size(batch_size):
    estimates = {k: _yaw(0.01 * k) for k in range(5)}
    stub = _Stub(5, estimates)
    run = estimate(stub, _frames(5), np.eye(4), [0, 1, 2, 3, 4], batch_size=batch_size, overlays=0, progress=False)
    assert [k for ks in stub.seen for k in ks] == [0, 1, 2, 3, 4]
    assert max(len(ks) for ks in stub.seen) == min(batch_size, 5)
    assert run.frame_ids == [f"f{k}" for k in range(5)]
    for k in range(5):
        np.testing.assert_allclose(run.T_stages[k, -1], estimates[k], atol=0)


def test_alignment_check_scores_used_frames_spread_evenly_rounded(monkeypatch):
    """Of 6 used frames (one rejected in between) 4 are scored: positions round(0, 5/3, 10/3, 5) = 0, 2, 3, 5 of
    the used ones, i.e. frames 0, 3, 4, 6 of the selection; never a rejected frame."""
    scored = []
    monkeypatch.setattr(
        calibrate_module,
        "compare_alignment",
        lambda frames, calibrations, min_depth: (
            scored.append([f.frame_id for f in frames]) or {"verdict": "inconclusive"}
        ),
    )
    run = _run(7, points={1: 0})
    assert calibrate_module.alignment_check(run, _frames(7), None, 1.0, 4) == {
        "verdict": "inconclusive",
        "warning": None,
    }
    calibrate_module.alignment_check(run, _frames(7), None, 1.0, 20)
    assert scored == [["f0", "f3", "f4", "f6"], ["f0", "f2", "f3", "f4", "f5", "f6"]]


# ------------------------------------------------------------------------------------- the run folder


def test_the_command_writes_a_whole_run_folder_and_records_it(rig, tmp_path, use_cascade, capsys):
    """One run through ``main``: the files it lists are those written (flat overlay names), calibration.yaml is
    calibration.json in the same key order under its comment line, the JSON keeps its σ as it is (not \\u03c3), the
    files are readable as the umask says and the umask is left as it was, ``latest`` is relative (the folder can
    move), the record holds the crop, the input calibration files, the path as given, format 3 and a UTC time,
    the printed summary lists the files, --quiet prints nothing to stderr, and --strict exits 0 without a
    warning. The command line is recorded shell-quoted (an --out with a space)."""
    use_cascade(still_cascade())
    out = tmp_path / "my out"
    args = _options(rig, out, "--quiet", "--strict", "--overlays", "2", "--check-frames", "0", "--ros-frames",
                    "cam_optical", "velodyne")
    before = os.umask(0o027)
    try:
        assert main(["calibrate", *args]) == 0
        assert os.umask(0o027) == 0o027
    finally:
        os.umask(before)
    captured = capsys.readouterr()
    assert captured.err == ""
    folder = out / "run-001"
    written = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    summary = json.loads((folder / "calibration.json").read_text())
    assert summary["files"] == written
    stems = [f"rig_{k:06d}" for k in (0, 5)]
    assert written == sorted(
        [
            "calib.yaml",
            "calibration.json",
            "calibration.yaml",
            "estimates.csv",
            "report.md",
            *(f"overlays/{s}.png" for s in stems),
        ]
    )
    text = (folder / "calibration.yaml").read_text()
    assert text.startswith("# regnet calibrate: estimated LiDAR -> camera calibration (docs/calibrate.md)\n")
    record = yaml.safe_load(text)
    assert (
        record == summary and list(record) == list(summary) and list(summary)[:3] == ["format", "created", "provenance"]
    )
    raw = (folder / "calibration.json").read_text()
    assert "applied at 3.5 robust σ" in raw and "\\u" not in raw and raw.endswith("}\n")
    for p in [folder, *folder.rglob("*")]:
        assert p.stat().st_mode & 0o777 == (0o750 if p.is_dir() else 0o640), p
    assert os.readlink(out / "latest") == "run-001"
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []

    assert summary["format"] == 3
    created = dt.datetime.fromisoformat(summary["created"])
    assert created.utcoffset() == dt.timedelta(0)
    assert abs((dt.datetime.now(dt.UTC) - created).total_seconds()) < 3600
    assert summary["data"]["crop"] == list(CROP) and summary["data"]["path"] == str(rig)
    assert summary["data"]["calibration_files"] == [str(rig / "calib.yaml")]
    assert summary["cascade"]["file"] == "any.yaml" and "alignment" not in summary
    assert summary["ros_tf"]["parent_frame"] == "cam_optical" and summary["ros_tf"]["child_frame"] == "velodyne"
    assert summary["command"]["line"] == shlex.join(["regnet", "calibrate", *args])
    assert f"'{out}'" in summary["command"]["line"]
    assert f"wrote {folder} ({', '.join(written)})" in captured.out
    report = (folder / "report.md").read_text()
    assert "* frames: 6 of 6 selected, **6 used**, 0 rejected\n" in report and "max_frames all" in report
    assert "Top: the initial calibration; below: the estimate.\n" in report
    assert all(f"![{s}](overlays/{s}.png)" in report for s in stems)
    header = (folder / "estimates.csv").read_text().splitlines()[0]
    assert header.endswith(",angle_deg,translation_m")  # no reference: no error columns

    moved = tmp_path / "moved"
    out.rename(moved)
    assert (moved / "latest" / "calibration.json").is_file()


def test_without_quiet_the_progress_bar_goes_to_stderr(rig, tmp_path, use_cascade, capsys):
    use_cascade(still_cascade())
    assert main(["calibrate", *_options(rig, tmp_path / "out", "--overlays", "0", "--check-frames", "0")]) == 0
    err = capsys.readouterr().err
    assert "regnet calibrate" in err and "6/6" in err


def test_rejected_frames_are_counted_by_reason_in_the_report(rig, tmp_path):
    """With one scan all but behind the camera the report's frames line names it: "(1 too_few_points)"."""
    sparse = tmp_path / "rig"
    shutil.copytree(rig, sparse)
    scan = np.fromfile(sparse / "points" / "000001.bin", dtype=np.float32).reshape(-1, 4)
    ahead = np.flatnonzero(scan[:, 0] > 0)[100:]
    scan[ahead, 0] *= -1  # the camera looks along LiDAR +x: 100 points stay in front of it
    scan.tofile(sparse / "points" / "000001.bin")
    folder, summary = calibrate(still_cascade(), sparse, tmp_path / "out", overlays=0, check_frames=0, progress=False)
    assert summary["frames"]["rejected_by_reason"] == {"too_few_points": 1}
    report = (folder / "report.md").read_text()
    assert "* frames: 6 of 6 selected, **5 used**, 1 rejected (1 too_few_points)\n" in report
    assert "* command: `calibrate() from Python` in " in report


def _alignment(warning: str | None) -> dict:
    verdict = "worse" if warning else "inconclusive"
    return {
        "what": "edge-alignment score",
        "frames": 2,
        "initial": 0.3,
        "estimate": 0.2,
        "change": -1 / 3,
        "estimate_higher_on": 0,
        "verdict": verdict,
        "per_frame": [],
        "warning": warning,
    }


def test_the_alignment_checks_warning_counts_for_strict_and_goes_to_stderr(
    rig, tmp_path, use_cascade, monkeypatch, capsys
):
    """A `worse` verdict's warning: on stderr as `regnet calibrate: warning: …`, in report.md, and --strict exits 3
    for it alone; the report's score table has 4 decimals; without a warning the report has none."""
    use_cascade(still_cascade())
    monkeypatch.setattr(calibrate_module, "alignment_check", lambda *a, **k: _alignment("it got worse"))
    args = ["calibrate", *_options(rig, tmp_path / "out", "--quiet", "--overlays", "0")]
    assert main(args) == 0
    assert main([*args, "--strict"]) == calibrate_module.EXIT_WARNED == 3
    captured = capsys.readouterr()
    assert captured.err == "regnet calibrate: warning: it got worse\n" * 2
    assert "warning" not in captured.out
    report = (tmp_path / "out" / "latest" / "report.md").read_text()
    assert "| initial calibration | 0.3000 |\n| estimate | 0.2000 |\n" in report
    assert "> **Warning:** it got worse." in report
    monkeypatch.setattr(calibrate_module, "alignment_check", lambda *a, **k: _alignment(None))
    assert main([*args, "--strict"]) == 0
    assert "Warning" not in (tmp_path / "out" / "latest" / "report.md").read_text()


def test_the_default_out_is_runs_calibrate_name_under_the_working_folder(rig, tmp_path, monkeypatch):
    """And the data path is recorded as given, relative."""
    monkeypatch.chdir(tmp_path)
    data = Path(os.path.relpath(rig, tmp_path))
    folder, summary = calibrate(still_cascade(), data, overlays=0, check_frames=0, progress=False)
    assert folder == Path("runs") / "calibrate" / "rig" / "run-001"
    assert (tmp_path / folder / "calibration.json").is_file() and summary["data"]["path"] == str(data)


def test_the_run_is_assembled_under_a_hidden_name_and_removed_when_interrupted(rig, tmp_path, monkeypatch):
    names = []
    real = calibrate_module.write_run

    def spy(run, summary, source, folder, *args):
        names.append(folder.name)
        return real(run, summary, source, folder, *args)

    monkeypatch.setattr(calibrate_module, "write_run", spy)
    calibrate(still_cascade(), rig, tmp_path / "out", overlays=0, check_frames=0, progress=False)
    assert names[0].startswith(".run-") and names[0].endswith(".tmp")

    def interrupted(run, summary, source, folder, *args):
        (folder / "calibration.yaml").write_text("half")
        raise KeyboardInterrupt

    monkeypatch.setattr(calibrate_module, "write_run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        calibrate(still_cascade(), rig, tmp_path / "out", overlays=0, check_frames=0, progress=False)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["latest", "run-001"]


def _finished(out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".run-x.tmp"
    tmp.mkdir()
    (tmp / "report.md").write_text("done\n")
    return tmp


def test_publish_numbers_after_the_highest_run_and_ignores_other_names(tmp_path):
    out = tmp_path / "out"
    for name in ("run-002", "run-009.bak", "run-010-old", "run-x"):
        (out / name).mkdir(parents=True)
    assert publish(_finished(out), out) == out / "run-003"
    assert os.readlink(out / "latest") == "run-003"


def test_publish_takes_the_next_number_when_a_concurrent_run_took_its_own(tmp_path, monkeypatch):
    """Between the count and the rename another run filled run-001: this one becomes run-002, not an error."""
    out = tmp_path / "out"
    (out / "run-001").mkdir(parents=True)
    (out / "run-001" / "report.md").write_text("the other run\n")
    numbers = iter([1, 2])
    monkeypatch.setattr(calibrate_module, "_next_run_number", lambda out: next(numbers))
    assert publish(_finished(out), out) == out / "run-002"
    assert (out / "run-001" / "report.md").read_text() == "the other run\n"


def test_publish_with_latest_a_real_folder_says_so_on_stderr_and_leaves_no_link_behind(tmp_path, capsys):
    out = tmp_path / "out"
    (out / "latest").mkdir(parents=True)
    final = publish(_finished(out), out)
    assert final == out / "run-001" and (final / "report.md").is_file()
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith(f"regnet calibrate: note: could not update {out / 'latest'}")
    assert sorted(p.name for p in out.iterdir()) == ["latest", "run-001"]


def test_out_through_a_link_to_the_folder_of_the_input_calibration_is_refused(tiny_synthetic_root, tmp_path):
    """The paths are compared as the file system resolves them: a link to the KITTI date folder (which holds the
    drive's calibration files but is no input folder itself) is that folder."""
    date = tiny_synthetic_root / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    source = open_source(drive)
    link = tmp_path / "link"
    link.symlink_to(date)
    with pytest.raises(ValueError, match=r"is the folder of the input calibration calib_cam_to_cam.txt"):
        check_out_dir(link, drive, source)
    with pytest.raises(ValueError, match=r"is the folder of the input calibration"):
        check_out_dir(drive / "..", drive, source)
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ValueError, match=r"is a file, not a folder"):
        check_out_dir(tmp_path / "a_file" / "out", drive, source)


def test_an_out_given_inside_the_recording_is_refused_without_the_default_hint(rig, tmp_path):
    with pytest.raises(ValueError) as caught:
        calibrate(still_cascade(), rig, rig / "out", overlays=0, check_frames=0, progress=False)
    assert str(caught.value).endswith("write results outside the recording")
    assert "the default" not in str(caught.value) and not (rig / "out").exists()


def test_the_initial_calibration_is_described_by_its_file_and_the_injected_phi(tiny_synthetic_root, tmp_path):
    """A KITTI raw drive's own calibration is its calib_velo_to_cam.txt (the last of its two files), and the
    injected φ is written value by value as given."""
    drive = tiny_synthetic_root / DRIVE.format(1)
    _, summary = calibrate(
        still_cascade(),
        drive,
        tmp_path / "out",
        inject=[1, 2, 3, 0.1, 0.2, 0.3],
        overlays=0,
        check_frames=0,
        progress=False,
    )
    assert summary["initial_calibration"] == (
        f"the data folder's own ({drive.parent / 'calib_velo_to_cam.txt'}), decalibrated by φ = roll 1°, pitch 2°, "
        "yaw 3°, x 0.1 m, y 0.2 m, z 0.3 m (--inject-decalibration)"
    )


# ------------------------------------------------------------------------------ warnings and calibration files


def test_the_range_warning_is_the_first_experts_and_a_crop_of_half_the_image_is_enough():
    wide = Expert.from_model(_Still(), PREPROCESSING, name="wide")
    narrow = replace(wide, name="narrow", max_rotation_deg=1.0, max_translation_m=0.1)
    assert (
        calibrate_module.input_warnings(
            transform_from_params([5, 0, 0, 0, 0, 0.5]), Cascade([wide, narrow]), SimpleNamespace()
        )
        == []
    )
    with pytest.warns(UserWarning, match="experts usually go from large to small ranges"):
        backwards = Cascade([narrow, wide])
    (warning,) = calibrate_module.input_warnings(
        transform_from_params([5, 0, 0, 0, 0, 0]), backwards, SimpleNamespace()
    )
    assert "(its first expert: ±1° / ±0.1 m per axis)" in warning
    half = SimpleNamespace(crop=SimpleNamespace(height=100, width=100), calib_image_size=(100, 200))
    assert calibrate_module.input_warnings(np.eye(4), Cascade([wide]), half) == []
    less = SimpleNamespace(crop=SimpleNamespace(height=100, width=99), calib_image_size=(100, 200))
    assert len(calibrate_module.input_warnings(np.eye(4), Cascade([wide]), less)) == 1


def test_images_too_low_for_the_crop_say_so_even_when_wide_enough(rig, tmp_path):
    """300 rows and 1300 columns do not hold a 370x1224 crop: the height alone decides."""
    low = tmp_path / "low"
    (low / "images").mkdir(parents=True)
    shutil.copytree(rig / "points", low / "points")
    source = open_source(rig)
    for f in source.image_files:
        image = cv2.imread(str(f))[:300]
        cv2.imwrite(str(low / "images" / f.name), np.pad(image, ((0, 0), (0, 1300 - image.shape[1]), (0, 0))))
    K = source.K.copy()
    K[1, 2] = 150.0
    write_rig_calib(low / "calib.yaml", K, source.T_cam_velo, (300, 1300))
    with pytest.raises(DataError, match=r"low: its 300x1300 images do not hold the 370x1224 crop"):
        calibrate(still_cascade(), low, tmp_path / "out", overlays=0, progress=False)


def test_read_calibration_takes_yml_and_upper_case_suffixes(rig, tmp_path):
    source = open_source(rig)
    T = source.T_cam_velo @ transform_from_params([1.0, -2.0, 0.5, 0.1, 0.2, -0.3])
    (tmp_path / "T.yml").write_text(yaml.safe_dump({"T_cam_velo": T.tolist()}))
    (tmp_path / "T.JSON").write_text(json.dumps({"T_cam_velo": T.tolist()}))
    np.save(tmp_path / "T.npy", T)
    (tmp_path / "T.npy").rename(tmp_path / "T.NPY")
    for name in ("T.yml", "T.JSON", "T.NPY"):
        np.testing.assert_allclose(read_calibration(tmp_path / name, source), T, atol=1e-12, err_msg=name)


def test_an_init_files_own_warnings_come_before_those_of_the_calibration_it_holds(rig, tmp_path):
    """What the --init file says of itself (another camera's K) is the first warning, then what its T_cam_velo does
    (the camera 7 m from the LiDAR): the file's words came after the derived ones before, when both were given."""
    source = open_source(rig)
    K = source.calib_K.copy()
    K[0, 0] = K[1, 1] = 800.0
    T = source.T_cam_velo.copy()
    T[:3, 3] = [0.0, 0.0, 7.0]
    init = write_rig_calib(tmp_path / "other.yaml", K, T, source.calib_image_size)
    with pytest.warns(UserWarning) as caught:
        _, summary = calibrate(
            still_cascade(), rig, tmp_path / "out", init=init, overlays=0, check_frames=0, min_points=0, progress=False
        )
    assert [str(w.message) for w in caught][:1] == [summary["warnings"][0]]
    assert len(summary["warnings"]) == 2
    assert summary["warnings"][0].startswith(f"{init}: its K / image_size differ from those of the data")
    assert summary["warnings"][1].startswith(
        "the initial calibration: T_cam_velo puts the camera 7.00 m from the LiDAR"
    )
