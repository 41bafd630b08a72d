"""`regnet monitor`: a step decalibration injected half-way through a synthetic drive is flagged once the
sliding window sees it (exact expert), the exit status and log lines, and the injection itself.

The exact expert (:class:`TruthOracle`) knows each frame's true calibration, so the numbers are exact; the
4-step smoke expert drives the command end to end (exit codes, printed lines, the CSV log).
"""

from __future__ import annotations

import csv
import io
import math
import shutil
import warnings
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import regnet_pl.cascade as cascade_module
from regnet_pl.calibrate import AXES, transform_from_params
from regnet_pl.cascade import Cascade, Expert, Preprocessing
from regnet_pl.cli import main
from regnet_pl.data.frame import DataError
from regnet_pl.data.rig import open_source
from regnet_pl.monitor import (
    EXIT_FLAGGED,
    EXIT_OK,
    OnlineMonitor,
    StepDecalibration,
    _cross_check,
    _csv,
    _fmt,
    monitor,
    stream,
)

REPO = Path(__file__).resolve().parents[1]
CROP = (370, 1224)
STEP = [0.8, 0.0, 0.0, 0.12, 0.0, 0.0]  # roll 0.8°, x 12 cm: the translation is what leaves 0.5° / 5 cm



@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """One synthetic drive of 8 frames (KITTI raw layout)."""
    from regnet_pl.data.synthetic import generate

    (folder,) = generate(tmp_path_factory.mktemp("monitor"), drives=1, frames=8, seed=1, progress=False)
    return folder


class TruthOracle:
    """An exact expert: the decalibration of the projection it was given against each frame's true
    calibration, which :class:`Recording` notes as the frames are read."""

    def __init__(self) -> None:
        self.projected: list[torch.Tensor] = []
        self.truths: list[np.ndarray] = []
        self.hparams = {"input_size": Preprocessing(CROP, 0.2, 3, 1.0).network_size(CROP)}

    def predict_phi(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        T = self.projected[-1]
        truth = torch.from_numpy(np.stack(self.truths[-len(T) :]))
        return torch.linalg.inv(truth) @ T


class Recording:
    """A source wrapper that tells the oracle the true calibration of every frame it hands out."""

    def __init__(self, source, oracle: TruthOracle) -> None:
        self.source, self.oracle = source, oracle
        self.name, self.K, self.T_cam_velo, self.image_size = (
            source.name,
            source.K,
            source.T_cam_velo,
            source.image_size,
        )

    def __len__(self) -> int:
        return len(self.source)

    truth: np.ndarray | None = None  # set: every frame's true calibration, as the oracle is told

    def __getitem__(self, i):
        frame = self.source[i]
        self.oracle.truths.append(frame.T_cam_velo if self.truth is None else self.truth)
        return frame


def oracle_setup(monkeypatch, source) -> tuple[Cascade, Recording]:
    oracle = TruthOracle()
    real = cascade_module.project_inverse_depth

    def spy(points, K, T, *args, **kwargs):
        oracle.projected.append(T.detach().clone().cpu())
        return real(points, K, T, *args, **kwargs)

    monkeypatch.setattr(cascade_module, "project_inverse_depth", spy)
    cascade = Cascade([Expert.from_model(oracle, Preprocessing(CROP, 0.2, 3, 1.0), name="oracle")])
    return cascade, Recording(source, oracle)


def test_a_step_half_way_is_flagged_once_the_window_sees_it(drive, monkeypatch, capsys):
    source = StepDecalibration(open_source(drive, crop=CROP), 4, transform_from_params(STEP))
    cascade, recording = oracle_setup(monkeypatch, source)
    status, steps, events = monitor(
        cascade,
        recording,
        source.T_cam_velo,
        range(8),
        window=4,
        tolerance_deg=0.5,
        tolerance_m=0.05,
        batch_size=3,
    )
    assert status == EXIT_FLAGGED
    # mean over 4 frames: after the 1st frame past the step 3 cm, after the 2nd 6 cm > 5 cm
    assert [s.exceeded for s in steps] == [False] * 5 + [True] * 3
    assert [s.warm for s in steps] == [False] * 3 + [True] * 5
    assert [s.translation_m for s in steps[4:]] == pytest.approx([0.03, 0.06, 0.09, 0.12], abs=1e-6)
    assert events[0] == (
        "DECALIBRATION frame 5 (2011_09_26_drive_0001/0000000005): 0.400° / 0.0600 m exceeds "
        "tolerance 0.5° / 0.05 m"
    )
    # the cross-check waits for 5 frames from the flag on; the recording ends after 3
    assert len(events) == 2 and events[1].startswith("  edge alignment of frames 5-7 (after the flag): initial ")
    assert "higher on" in events[1] and "of 3 frames)" in events[1]
    # once the window holds only frames past the step, the estimate is the step and the new true calibration
    assert steps[-1].decalibration == pytest.approx(STEP, abs=1e-5)
    np.testing.assert_allclose(steps[-1].T_filtered, steps[-1].T_true, atol=1e-6)
    out, err = capsys.readouterr()
    assert err.strip() == "\n".join(events)
    assert sum(line.startswith("frame ") for line in out.splitlines()) == 8
    assert "[warming up]" in out and "[EXCEEDS]" in out


class BrokenOracle(TruthOracle):
    """The exact expert, but NaN on the frames at the given positions (a network with NaN weights)."""

    def __init__(self, broken: set[int]) -> None:
        super().__init__()
        self.broken, self.seen = broken, 0

    def predict_phi(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        phi = super().predict_phi(image, depth)
        for k in range(len(phi)):
            if self.seen + k in self.broken:
                phi[k] = float("nan")
        self.seen += len(phi)
        return phi


def _broken_setup(monkeypatch, source, broken: set[int]) -> tuple[Cascade, Recording]:
    cascade, recording = oracle_setup(monkeypatch, source)
    oracle = BrokenOracle(broken)
    oracle.projected, oracle.truths = recording.oracle.projected, recording.oracle.truths
    recording.oracle = oracle
    cascade.experts[0].model = oracle
    return cascade, recording


def test_a_non_finite_estimate_does_not_hide_a_step_regression(drive, monkeypatch, capsys, tmp_path):
    # regression: a NaN estimate made the next `window` filtered values NaN, and NaN > tolerance is False,
    # so those frames read "ok" and a decalibration in them was never flagged
    source = StepDecalibration(open_source(drive, crop=CROP), 2, transform_from_params(STEP))
    cascade, recording = _broken_setup(monkeypatch, source, {3})
    status, steps, events = monitor(cascade, recording, source.T_cam_velo, range(8), window=2, batch_size=3,
                                    csv_path=tmp_path / "log.csv")
    assert status == EXIT_FLAGGED
    assert [s.estimate_finite for s in steps] == [True] * 3 + [False] + [True] * 4
    assert all(np.isfinite(s.T_filtered).all() for s in steps)
    # flagged at frame 2 and still at frames 3-4, whose window held the NaN (which said "back within
    # tolerance" at frame 3 and flagged a second time at frame 5)
    assert [s.exceeded for s in steps] == [False] * 2 + [True] * 6
    assert [e.split(" (")[0] for e in events if not e.startswith("  ")] == ["DECALIBRATION frame 2"]
    out, err = capsys.readouterr()
    assert "frame 3 " in out and "this frame's estimate is not finite, left out" in out
    assert "warning: the cascade's estimate was not finite on 1 of 8 frames" in err
    header, *rows = (line.split(",") for line in (tmp_path / "log.csv").read_text().splitlines())
    assert [row[header.index("estimate_finite")] for row in rows] == ["1"] * 3 + ["0"] + ["1"] * 4


class FewPoints:
    """``source`` with only 10 LiDAR points on the frames ``sparse``, whose calibration (what the exact expert
    estimates there) is off by :data:`STEP`: should they enter the filter, they would be flagged."""

    def __init__(self, source, sparse: set[int]) -> None:
        self.source, self.sparse = source, sparse
        self.name, self.K, self.T_cam_velo, self.image_size = (
            source.name, source.K, source.T_cam_velo, source.image_size)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int):
        frame = self.source[index]
        if index not in self.sparse:
            return frame
        return replace(frame, points=frame.points[:10], T_cam_velo=frame.T_cam_velo @ transform_from_params(STEP))


def test_frames_without_points_in_view_are_left_out_not_read_as_a_drift_regression(drive, monkeypatch, capsys,
                                                                                     tmp_path):
    """A frame with no LiDAR point in the image (a T in the wrong frame or units, an empty scan) gave the
    network nothing to match, and its estimate was flagged as a decalibration (found by an own-rig walkthrough:
    exit 3 on a T in mm, where regnet calibrate refused the same folder)."""
    source = open_source(drive, crop=CROP)
    cascade, recording = oracle_setup(monkeypatch, FewPoints(source, {2, 3}))
    status, steps, events = monitor(cascade, recording, source.T_cam_velo, range(8), window=2,
                                    csv_path=tmp_path / "log.csv")
    assert status == EXIT_OK and events == []
    assert [s.used for s in steps] == [True] * 2 + [False] * 2 + [True] * 4
    assert all(s.points_in_view <= 10 for s in steps[2:4]) and all(s.points_in_view > 500 for s in steps[4:])
    assert [s.warm for s in steps] == [False, True, True, True, True, True, True, True]
    out, err = capsys.readouterr()
    assert "frame 2 " in out and "LiDAR points in the image under H_init, left out" in out
    assert "warning: 2 of 8 frames had fewer than 500 LiDAR points in the image" in err
    header, *rows = (line.split(",") for line in (tmp_path / "log.csv").read_text().splitlines())
    assert [row[header.index("used")] for row in rows] == ["1", "1", "0", "0", "1", "1", "1", "1"]


def test_no_frame_with_points_in_view_is_an_error_naming_the_calibration(drive, monkeypatch):
    source = open_source(drive, crop=CROP)
    cascade, recording = oracle_setup(monkeypatch, source)
    T_mm = source.T_cam_velo.copy()
    T_mm[:3, 3] *= 1000
    with pytest.raises(ValueError, match="all 8 frames have fewer than 500 LiDAR points in the image under the "
                                         "initial calibration .* in metres"):
        monitor(cascade, recording, T_mm, range(8), window=3, quiet=True)


def test_a_run_that_monitored_nothing_keeps_an_earlier_csv_regression(drive, monkeypatch, capsys, tmp_path):
    """A run that fails at the end (no frame with points in view: exit 2) replaced an earlier --csv log with its own
    rows; its frames go to the partial CSV, as an interrupted run's do."""
    source = open_source(drive, crop=CROP)
    cascade, recording = oracle_setup(monkeypatch, source)
    T_mm = source.T_cam_velo.copy()
    T_mm[:3, 3] *= 1000
    log = tmp_path / "mon.csv"
    log.write_text("the earlier run's log\n")
    with pytest.raises(ValueError, match="all 8 frames have fewer than 500 LiDAR points"):
        monitor(cascade, recording, T_mm, range(8), window=3, quiet=True, csv_path=log)
    assert log.read_text() == "the earlier run's log\n"
    rows = list(csv.DictReader((tmp_path / "mon.partial.csv").read_text().splitlines()))
    assert len(rows) == 8 and {r["used"] for r in rows} == {"0"}
    assert f"wrote the 8 frames seen before the error to {tmp_path / 'mon.partial.csv'}" in capsys.readouterr().err


def test_a_recording_whose_used_frames_never_fill_the_warm_up_is_an_error_not_ok_regression(drive, monkeypatch):
    """With frames left out, a monitor that could never flag anything exited 0 (found by a review)."""
    source = open_source(drive, crop=CROP)
    cascade, recording = oracle_setup(monkeypatch, FewPoints(source, set(range(6))))
    with pytest.raises(ValueError, match=r"only 2 of 8 frames could be used \(0 with a non-finite estimate, 6 with "
                                         r"fewer than 500 LiDAR points .*\), fewer than the warm-up of 3"):
        monitor(cascade, recording, source.T_cam_velo, range(8), window=3, quiet=True)
    cascade, recording = _broken_setup(monkeypatch, FewPoints(source, {0, 1, 2, 3}), {4, 5, 6, 7})
    with pytest.raises(ValueError, match=r"only 0 of 8 frames could be used \(4 with a non-finite estimate, 4 with "
                                         r"fewer than 500 LiDAR points in the image under the initial calibration "
                                         r"\(at most \d\d?;"):
        monitor(cascade, recording, source.T_cam_velo, range(8), window=3, quiet=True)


def test_a_cascade_that_never_gives_a_finite_estimate_is_an_error_not_ok(drive, monkeypatch):
    source = open_source(drive, crop=CROP)
    cascade, recording = _broken_setup(monkeypatch, source, set(range(8)))
    with pytest.raises(ValueError, match="not finite on any of the 8 frames, so nothing was monitored"):
        monitor(cascade, recording, source.T_cam_velo, range(8), window=3, quiet=True)


def test_within_tolerance_throughout_exits_0(drive, monkeypatch, capsys):
    source = open_source(drive, crop=CROP)
    cascade, recording = oracle_setup(monkeypatch, source)
    status, steps, events = monitor(cascade, recording, source.T_cam_velo, range(8), window=3, quiet=True)
    assert status == EXIT_OK and events == [] and len(steps) == 8
    assert max(s.angle_deg for s in steps) < 1e-4 and max(s.translation_m for s in steps) < 1e-6
    assert "frame 0" not in capsys.readouterr().out  # quiet: only the summary


def test_a_step_that_is_undone_comes_back_within_tolerance(drive, monkeypatch):
    phi = transform_from_params(STEP)
    source = StepDecalibration(
        StepDecalibration(open_source(drive, crop=CROP), 2, phi), 5, np.linalg.inv(phi)
    )
    cascade, recording = oracle_setup(monkeypatch, source)
    status, steps, events = monitor(
        cascade, recording, source.T_cam_velo, range(8), window=2, warmup=1, method="median"
    )
    assert status == EXIT_FLAGGED
    assert [s.exceeded for s in steps] == [False, False, True, True, True, True, False, False]
    # frame 6 completes the flag's cross-check (frames 2-6) and comes back within tolerance
    assert [e[:50] for e in events] == [
        "DECALIBRATION frame 2 (2011_09_26_drive_0001/00000",
        "  edge alignment of frames 2-6 (after the flag): i",
        "back within tolerance at frame 6 (2011_09_26_drive",
    ]


def test_an_estimate_hovering_at_the_tolerance_is_one_flag_regression(drive, monkeypatch):
    """A knock of about the tolerance's size, its estimate 0.52°, 0.48°, 0.52°, … was one flag per crossing; with the
    hysteresis it clears only within 80 % of the tolerances (here at frame 7, back to 0°)."""
    up, down = transform_from_params([0.04, 0, 0, 0, 0, 0]), transform_from_params([-0.04, 0, 0, 0, 0, 0])
    source = StepDecalibration(open_source(drive, crop=CROP), 2, transform_from_params([0.52, 0, 0, 0, 0, 0]))
    for k, step in ((3, down), (4, up), (5, down), (6, up), (7, transform_from_params([-0.52, 0, 0, 0, 0, 0]))):
        source = StepDecalibration(source, k, step)
    cascade, recording = oracle_setup(monkeypatch, source)
    _, steps, events = monitor(cascade, recording, source.T_cam_velo, range(8), window=1, warmup=1, quiet=True,
                               check_frames=0)
    assert [round(s.angle_deg, 2) for s in steps] == [0, 0, 0.52, 0.48, 0.52, 0.48, 0.52, 0]
    assert [s.exceeded for s in steps] == [False, False, True, True, True, True, True, False]
    assert [s.beyond for s in steps] == [False, False, True, False, True, False, True, False]
    assert _fmt(steps[3]).endswith("[flagged, not yet back]") and _fmt(steps[4]).endswith("[EXCEEDS]")
    # the CSV tells the two apart too: its exceeded column alone read 0.48° as beyond a 0.5° tolerance
    rows = list(csv.DictReader(io.StringIO(_csv(steps))))
    assert [(r["exceeded"], r["beyond"]) for r in rows[2:5]] == [("1", "1"), ("1", "0"), ("1", "1")]
    assert [e.split(" (")[0] for e in events] == ["DECALIBRATION frame 2", "back within tolerance at frame 7"]
    assert events[-1].endswith("(within 80% of it)")
    # without it, every crossing
    cascade, recording = oracle_setup(monkeypatch, source)
    _, steps, _ = monitor(cascade, recording, source.T_cam_velo, range(8), window=1, warmup=1, quiet=True,
                          check_frames=0, clear_fraction=1.0)
    assert [s.exceeded for s in steps] == [False, False, True, False, True, False, True, False]


@pytest.mark.parametrize(
    "check_frames, checked",
    [(3, ["2-4", "4-6"]),  # the first check is complete on the frame the second flag lands on
     (5, ["2-3", "4-7"]),  # flagged again first: the first check takes the frames up to it; the last, to the end
     # regression: --check-frames 1 checked no frame at the first flag ("nan -> nan ... of 0 frames" at the second)
     (1, ["2", "4"])],
)
def test_a_second_flag_before_a_cross_check_is_complete(drive, monkeypatch, check_frames, checked):
    # regression: with the second flag on the first check's last frame, that frame was left out of the check
    phi = transform_from_params(STEP)
    source = StepDecalibration(StepDecalibration(StepDecalibration(open_source(drive, crop=CROP), 2, phi), 3,
                                                 np.linalg.inv(phi)), 4, phi)
    cascade, recording = oracle_setup(monkeypatch, source)
    _, steps, events = monitor(cascade, recording, source.T_cam_velo, range(8), window=1, warmup=1, quiet=True,
                               check_frames=check_frames)
    assert [s.exceeded for s in steps] == [False, False, True, False, True, True, True, True]
    flags = [e.split(" (")[0] for e in events if not e.startswith("  ")]
    assert flags == ["DECALIBRATION frame 2", "back within tolerance at frame 3", "DECALIBRATION frame 4"]
    checks = [e for e in events if e.startswith("  edge alignment")]
    assert [e.split()[4] for e in checks] == checked
    assert all("nan" not in e for e in checks)
    if check_frames == 1:  # each right after its flag, on the flagged frame alone
        assert [e.split(" (")[0] for e in events] == [
            "DECALIBRATION frame 2", "  edge alignment of frame 2", "back within tolerance at frame 3",
            "DECALIBRATION frame 4", "  edge alignment of frame 4"]


def test_flags_are_cross_checked_with_the_edge_alignment_of_the_frames_after_them(kitti_sample_root, monkeypatch):
    # Regression: the synthetic-trained bench cascade flagged the KITTI sample's own (good) calibration as
    # 2.42° / 0.30 m off, and nothing said that the images did not agree. Real images: the score is
    # reliable there (tests/test_alignment.py).
    data = kitti_sample_root / "2011_09_26" / "2011_09_26_drive_unknown_sync"
    plain = open_source(data, crop=CROP)

    # a cascade that knows a wrong calibration (yaw 0.8°, x 70 cm): a false alarm, and the images say so
    wrong = plain.T_cam_velo @ transform_from_params([0, 0, 0.8, 0.7, 0, 0])
    cascade, recording = oracle_setup(monkeypatch, plain)
    recording.truth = wrong  # every frame's "truth", as the oracle sees it
    status, _, events = monitor(cascade, recording, plain.T_cam_velo, range(10), window=2, quiet=True)
    assert status == EXIT_FLAGGED and events[0].startswith("DECALIBRATION frame 1 ")
    assert events[1].startswith("  edge alignment of frames 1-5 (after the flag): ")
    assert events[1].endswith("of 5 frames): worse; the images do not support the flag: suspect the cascade "
                              "(trained on other data?) before the rig")

    # a real knock of the LiDAR at frame 3 (1.5° roll, 15 cm sideways), exact expert: the images support it
    source = StepDecalibration(plain, 3, transform_from_params([1.5, 0, 0, 0, 0.15, 0]))
    cascade, recording = oracle_setup(monkeypatch, source)
    status, steps, events = monitor(cascade, recording, source.T_cam_velo, range(10), window=2, quiet=True)
    assert status == EXIT_FLAGGED and events[0].startswith("DECALIBRATION frame 3 ")
    assert events[1].startswith("  edge alignment of frames 3-7 (after the flag): ")
    assert events[1].endswith("of 5 frames): better; the images support the flag")

    # regression: frames left out (too few points in view) were scored too, at 0 under both calibrations: "higher
    # on 2 of 5 frames): inconclusive" for the knock the two frames that can be scored support
    cascade, recording = oracle_setup(monkeypatch, FewPoints(source, {5, 6, 7}))
    status, steps, events = monitor(cascade, recording, source.T_cam_velo, range(10), window=2, quiet=True)
    assert status == EXIT_FLAGGED and [s.used for s in steps[3:8]] == [True, True, False, False, False]
    assert events[1].startswith("  edge alignment of frames 3-7 (after the flag; 3 left out, not used by the "
                                "filter): ")
    assert events[1].endswith("higher on 2 of 2 frames): better; the images support the flag")
    assert _cross_check([], 3, steps[3], source.T_cam_velo, 1.0, left_out=1) == (
        "  edge alignment of frame 3 (after the flag; 1 left out, not used by the filter): not checked, no frame to "
        "score")

    # --check-frames 0: no cross-check
    cascade, recording = oracle_setup(monkeypatch, source)
    _, _, events = monitor(cascade, recording, source.T_cam_velo, range(10), window=2, quiet=True, check_frames=0)
    assert len(events) == 1


def test_step_injection_moves_the_lidar_not_the_world(drive):
    """Points of the moved LiDAR, through the new true calibration, are where the old ones were (camera)."""
    plain = open_source(drive, crop=CROP)
    phi = transform_from_params([3.0, -2.0, 1.0, 0.4, -0.3, 0.2])
    stepped = StepDecalibration(plain, 2, phi)
    before, after = plain[5], stepped[5]
    np.testing.assert_allclose(after.T_cam_velo, plain.T_cam_velo @ np.linalg.inv(phi), atol=1e-12)

    def in_camera(frame):
        return frame.points[:, :3].astype(np.float64) @ frame.T_cam_velo[:3, :3].T + frame.T_cam_velo[:3, 3]

    np.testing.assert_allclose(in_camera(after), in_camera(before), atol=1e-4)  # points are stored as float32
    np.testing.assert_array_equal(stepped[1].points, plain[1].points)  # before the step: untouched
    with pytest.raises(ValueError, match="--inject-step frame must be in 0..7"):
        StepDecalibration(plain, 8, phi)


# ---------------------------------------------------------------------------------- the command


@pytest.fixture(scope="module")
def cascade_file(tmp_path_factory, smoke_expert_ckpt) -> Path:
    path = tmp_path_factory.mktemp("monitor_cascade") / "online.yaml"
    path.write_text(f"name: tiny\nexperts:\n  - {smoke_expert_ckpt}\n")
    return path


def test_monitor_command_exit_codes_and_log(cascade_file, drive, tmp_path, capsys):
    base = [
        "monitor",
        "--cascade",
        str(cascade_file),
        "--data",
        str(drive),
        "--max-frames",
        "4",
        "--window",
        "2",
    ]
    assert (
        main([*base, "--tolerance-deg", "90", "--tolerance-m", "10", "--csv", str(tmp_path / "log.csv")]) == 0
    )
    out, err = capsys.readouterr()
    assert sum(line.startswith("frame ") for line in out.splitlines()) == 4 and "DECALIBRATION" not in err
    assert len((tmp_path / "log.csv").read_text().splitlines()) == 5
    # the 4-step expert is no judge of calibration, but any estimate leaves a zero tolerance
    rc = main(
        [
            *base,
            "--tolerance-deg",
            "0",
            "--tolerance-m",
            "0",
            "--inject-step",
            "2",
            "1",
            "0",
            "0",
            "0.1",
            "0",
            "0",
            "--quiet",
        ]
    )
    out, err = capsys.readouterr()
    assert rc == 3
    assert err.startswith("DECALIBRATION frame 1 (2011_09_26_drive_0001/0000000001): ")
    assert "injected step at frame 2" in out


def test_monitor_command_injects_its_step_from_the_frame_on(drive, tmp_path, monkeypatch, capsys):
    """--inject-step 2 …: frames 0-1 keep the calibration T, frames 2 on carry T·inverse(φ). The exact expert
    (given each frame's true calibration as the command reads it) makes the logged φ̄ that of the truth: 0,
    then half the step while the window of 2 straddles it, then φ; a huge tolerance, so nothing flags."""
    import regnet_pl.monitor as monitor_module

    step = [1.0, 0.0, 0.0, 0.1, 0.0, 0.0]
    cascade, recording = oracle_setup(monkeypatch, open_source(drive, crop=CROP))
    oracle = recording.oracle
    real_load = monitor_module.load_frames

    def load_frames(source, indices, data=None):
        frames = real_load(source, indices, data)
        oracle.truths += [f.T_cam_velo for f in frames]
        return frames

    monkeypatch.setattr(monitor_module, "load_frames", load_frames)
    monkeypatch.setattr(monitor_module, "Cascade", SimpleNamespace(from_yaml=lambda *args, **kwargs: cascade))
    log = tmp_path / "log.csv"
    rc = main(["monitor", "--cascade", str(tmp_path / "oracle.yaml"), "--data", str(drive), "--max-frames", "5",
               "--window", "2", "--tolerance-deg", "90", "--tolerance-m", "10", "--csv", str(log), "--quiet",
               "--inject-step", "2", *map(str, step)])
    out, err = capsys.readouterr()
    assert rc == EXIT_OK and "DECALIBRATION" not in err
    T = open_source(drive, crop=CROP).T_cam_velo
    moved = T @ np.linalg.inv(transform_from_params(step))
    assert len(oracle.truths) == 5
    for index, truth in enumerate(oracle.truths):
        np.testing.assert_allclose(truth, T if index < 2 else moved, atol=1e-12, rtol=0, err_msg=f"frame {index}")
    rows = list(csv.DictReader(log.read_text().splitlines()))
    assert [int(r["index"]) for r in rows] == [0, 1, 2, 3, 4]
    logged = np.array([[float(r[a]) for a in AXES] for r in rows])
    half = [0.5, 0, 0, 0.05, 0, 0]  # the mean of φ̂ = I (frame 1) and φ (frame 2): Rx(0.5°), x 5 cm
    np.testing.assert_allclose(logged, [[0] * 6, [0] * 6, half, step, step], atol=1e-5, rtol=0)
    assert [float(r["translation_m"]) for r in rows] == pytest.approx([0, 0, 0.05, 0.1, 0.1], abs=1e-6)
    assert [r["warm"] for r in rows] == ["0", "1", "1", "1", "1"] and {r["exceeded"] for r in rows} == {"0"}
    assert ("injected step at frame 2; the last estimate is 0.000° / 0.0000 m from the true calibration"
            in out)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--inject-step", "-1", "1", "0", "0", "0", "0", "0"], "--inject-step frame must be in 0..7"),
        # regression: "injected step at frame 9" was printed for a step that never entered the stream
        (["--inject-step", "9", "1", "0", "0", "0", "0", "0"],
         "--inject-step: frame 9 comes after the last selected frame, 7"),
        (["--max-frames", "4", "--inject-step", "5", "1", "0", "0", "0", "0", "0"],
         "--inject-step: frame 5 comes after the last selected frame, 3"),
        # regression: 8 frames and the default window of 20 could never flag, and exited 0
        (["--window", "20"], "8 frame(s) selected, fewer than the warm-up of 20 (--warmup, default --window)"),
        (["--warmup", "9"], "fewer than the warm-up of 9"),
        (
            ["--inject-step", "1.5", "1", "0", "0", "0", "0", "0"],
            "--inject-step: FRAME must be a frame index",
        ),
        # regressions: an OverflowError traceback, and "cannot convert float NaN to integer"
        (["--inject-step", "inf", "1", "0", "0", "0", "0", "0"], "--inject-step: FRAME must be a frame index, got inf"),
        (["--inject-step", "nan", "1", "0", "0", "0", "0", "0"], "--inject-step: FRAME must be a frame index, got nan"),
        (["--window", "0"], "--window must be >= 1 frame"),
        (["--check-frames", "-1"], "--check-frames must be >= 0 (0 = off), got -1"),
        (["--init", "missing.yaml"], "missing.yaml: calibration file not found"),
        # regression: a folder as --csv failed with a traceback after the whole stream
        (["--csv", "."], "--csv .: exists and is a folder"),
    ],
)
def test_monitor_bad_options(cascade_file, drive, capsys, extra, message):
    assert main(["monitor", "--cascade", str(cascade_file), "--data", str(drive), "--window", "2", *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.strip().count("\n") == 0


def test_monitor_never_writes_its_csv_over_an_input_regression(cascade_file, drive, capsys):
    # --csv calib.yaml replaced the rig's calibration with the CSV, and exited 0
    base = ["monitor", "--cascade", str(cascade_file), "--data", str(drive), "--window", "2", "--max-frames", "2"]
    calib = drive.parent / "calib_velo_to_cam.txt"
    before = calib.read_bytes()
    for out, message in ((calib, f"--csv {calib}: is the input file"),
                         (cascade_file, f"--csv {cascade_file}: is the input file"),
                         (drive / "image_02" / "data" / "log.csv", f"lies in the input folder {drive}")):
        assert main([*base, "--csv", str(out)]) == 2
        assert message in capsys.readouterr().err
    assert calib.read_bytes() == before and not (drive / "image_02" / "data" / "log.csv").exists()


def test_a_bad_frame_half_way_is_left_out_and_the_monitoring_goes_on_regression(cascade_file, drive, tmp_path,
                                                                                capsys):
    """A bad frame half-way (an unreadable image, an empty scan) ended the monitoring with exit 2: the frames after
    it were never looked at, and a drift flagged before it came back as exit 2, not 3."""
    data = tmp_path / drive.parent.name
    shutil.copytree(drive.parent, data)
    image = data / drive.name / "image_02" / "data" / "0000000003.png"
    image.write_bytes(b"broken")
    csv = tmp_path / "mon.csv"
    args = ["monitor", "--cascade", str(cascade_file), "--data", str(data / drive.name), "--window", "1",
            "--tolerance-deg", "90", "--tolerance-m", "10", "--csv", str(csv)]
    assert main(args) == 0
    out, err = capsys.readouterr()
    assert "frame 3 2011_09_26_drive_0001/0000000003: " in out and "could not be read, left out: " in out
    assert "unreadable image" in out and "warning: 1 of 8 frames could not be read" in err
    rows = csv.read_text().splitlines()
    assert len(rows) == 9 and rows[0].endswith(",used,problem") and "unreadable image" in rows[4]
    assert rows[4].split(",")[-2] == "0" and not (tmp_path / "mon.partial.csv").exists()
    # a flag before the bad frame is exit 3 still
    assert main([*args[:-6], "--tolerance-deg", "0", "--tolerance-m", "0", "--quiet"]) == EXIT_FLAGGED
    capsys.readouterr()
    # a truncated scan is refused before the stream starts, as regnet calibrate refuses it before any output
    scan = data / drive.name / "velodyne_points" / "data" / "0000000005.bin"
    scan.write_bytes(scan.read_bytes()[:-6])
    before = csv.read_text()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "0000000005.bin: size" in err and "is not a multiple of 16" in err and "wrote the" not in err
    assert csv.read_text() == before


def test_a_recording_whose_first_frames_cannot_be_read_is_refused_not_monitored(cascade_file, drive, tmp_path,
                                                                                capsys):
    data = tmp_path / drive.parent.name
    shutil.copytree(drive.parent, data)
    for png in (data / drive.name / "image_02" / "data").glob("*.png"):
        png.write_bytes(b"broken")
    assert main(["monitor", "--cascade", str(cascade_file), "--data", str(data / drive.name), "--window", "2",
                 "--quiet"]) == 2
    out, err = capsys.readouterr()
    assert "unreadable image" in err and "regnet check" in err and "left out" not in out


def test_a_sigterm_keeps_the_frames_seen_in_the_partial_csv_regression(cascade_file, drive, tmp_path):
    """systemctl stop / docker stop / timeout ended regnet monitor at once: no CSV, no partial CSV, no message."""
    import os
    import signal

    from regnet_pl.exits import terminated_as_exit

    cascade = Cascade.from_yaml(cascade_file)
    source = open_source(drive, crop=cascade.crop)

    class StoppedAtFrame4:
        name, K, T_cam_velo, image_size = source.name, source.K, source.T_cam_velo, source.image_size

        def __len__(self):
            return len(source)

        def __getitem__(self, i):
            if i == 4:
                os.kill(os.getpid(), signal.SIGTERM)
            return source[i]

    csv = tmp_path / "mon.csv"
    with pytest.raises(SystemExit) as stop, terminated_as_exit():
        monitor(cascade, StoppedAtFrame4(), source.T_cam_velo, range(8), window=2, csv_path=csv, quiet=True)
    assert stop.value.code == 143 and not csv.exists()
    assert len((tmp_path / "mon.partial.csv").read_text().splitlines()) == 1 + 4
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


# ---------------------------------------------------------------------------------- live frames


def test_pushing_live_frames_gives_the_steps_of_the_recording(cascade_file, drive):
    # a live rig hands over the camera's full image and a scan (N×3, with the NaN of missing returns)
    cascade = Cascade.from_yaml(cascade_file)
    full = open_source(drive)
    T = full.T_cam_velo @ transform_from_params([0.3, 0.0, 0.0, 0.04, 0.0, 0.0])  # a calibration a little off
    recorded = list(stream(cascade, open_source(drive, crop=cascade.crop), T, range(6), window=3, batch_size=2))
    live = OnlineMonitor(cascade, T, K=full.K, window=3)
    pushed = []
    for i in range(6):
        frame = full[i]
        assert frame.image.shape[:2] != cascade.crop
        points = np.concatenate([frame.points[:, :3], np.full((50, 3), np.nan, np.float32)])
        pushed.append(live.push(frame.image, points, f"cam/{i}"))
    assert [s.frame_id for s in pushed] == [f"cam/{i}" for i in range(6)]
    assert [s.index for s in pushed] == [s.index for s in recorded] == list(range(6))
    for a, b in zip(recorded, pushed, strict=True):
        assert (b.warm, b.exceeded, b.used, b.points_in_view) == (a.warm, a.exceeded, a.used, a.points_in_view)
        np.testing.assert_allclose(b.T_frame, a.T_frame, atol=1e-5)
        np.testing.assert_allclose(b.T_filtered, a.T_filtered, atol=1e-5)
        np.testing.assert_allclose(b.decalibration, a.decalibration, atol=1e-4)
        np.testing.assert_array_equal(b.T_true, T)
    assert recorded[-1].warm and live.position == 6


IMAGE, XYZ = np.zeros((375, 1242, 3), np.uint8), np.zeros((10, 3))


@pytest.mark.parametrize(("image", "points", "message"), [
    (IMAGE.astype(np.float32), XYZ, r"cam/0: the image must be H×W×3 uint8 RGB, got float32"),
    (IMAGE[..., 0], XYZ, r"cam/0: the image must be H×W×3 uint8 RGB, got uint8 \(375, 1242\)"),
    (IMAGE[:300], XYZ, r"cam/0: crop 370x1224 .* is larger than the image, 300x1242"),
    (IMAGE, np.zeros((10, 5)), r"cam/0: the points must be N×3 or N×4 floats"),
    (IMAGE, XYZ.astype(np.int32), r"cam/0: the points must be N×3 or N×4 floats"),
    # regression: a scan in millimetres was taken, and read as a 3.8° / 22 cm decalibration
    (IMAGE, np.full((10, 3), 5000.0) * [1, -1, 0.1] + np.arange(10)[:, None] * 1e4,
     r"cam/0: .* % of the points lie beyond 10000 m; expected float32 metres \(is it float64, or millimetres\?\)"),
])
def test_a_bad_live_frame_is_refused_naming_it(cascade_file, image, points, message):
    K = np.array([[700.0, 0.0, 620.5], [0.0, 700.0, 187.0], [0.0, 0.0, 1.0]])
    live = OnlineMonitor(Cascade.from_yaml(cascade_file), np.eye(4), K=K)
    with pytest.raises(DataError, match=message):
        live.push(image, points, "cam/0")
    assert live.position == 0


def test_live_monitor_bad_arguments(cascade_file):
    cascade = Cascade.from_yaml(cascade_file)
    with pytest.raises(ValueError, match=r"OnlineMonitor.frame: give the camera's intrinsics K"):
        OnlineMonitor(cascade, np.eye(4)).push(IMAGE, XYZ)
    with pytest.raises(ValueError, match=r"OnlineMonitor: K must be a finite 3x3 matrix"):
        OnlineMonitor(cascade, np.eye(4), K=np.eye(3)[:2])
    with pytest.raises(ValueError, match=r"OnlineMonitor: K's principal point .* lies outside the "
                                         r"375x1242 \(height x width\) image that image_size states"):
        OnlineMonitor(cascade, np.eye(4), K=[[700, 0, 1500], [0, 700, 180], [0, 0, 1]], image_size=(375, 1242))
    # the window's own check, not the warm-up's (which defaults to the window), named as the argument it is
    with pytest.raises(ValueError, match=r"window \(--window\) must be >= 1 frame, got 0"):
        OnlineMonitor(cascade, np.eye(4), window=0)
    with pytest.raises(ValueError, match=r"warmup \(--warmup\) must be >= 1"):
        OnlineMonitor(cascade, np.eye(4), warmup=0)
    with pytest.raises(ValueError, match=r"initial calibration"):
        OnlineMonitor(cascade, np.zeros((4, 4)))


def test_a_live_frame_is_the_frame_the_folder_source_gives(cascade_file, drive):
    cascade = Cascade.from_yaml(cascade_file)
    full, cropped = open_source(drive), open_source(drive, crop=cascade.crop)
    live = OnlineMonitor(cascade, full.T_cam_velo, K=full.K)
    frame, expected = live.frame(full[2].image, full[2].points, "cam/2"), cropped[2]
    np.testing.assert_array_equal(frame.image, expected.image)
    np.testing.assert_array_equal(frame.points, expected.points)
    np.testing.assert_allclose(frame.K, expected.K, atol=0)
    assert frame.points.dtype == np.float32 and frame.image_size == cascade.crop
    with warnings.catch_warnings():  # the missing returns of an organised cloud: dropped, nothing to warn of
        warnings.simplefilter("error")
        points = np.concatenate([full[2].points, [[np.inf, 0, 0, 0], [np.nan] * 4]]).astype(np.float32)
        np.testing.assert_array_equal(live.frame(full[2].image, points).points, expected.points)
    assert live.position == 0  # making a frame is not a step


def test_a_frame_that_cannot_be_used_leaves_the_live_monitor_as_it_was_regression(cascade_file, drive):
    # the filter took the estimates before a bad index raised, and the counters were half-advanced
    cascade = Cascade.from_yaml(cascade_file)
    full = open_source(drive)
    frames = [OnlineMonitor(cascade, full.T_cam_velo, K=full.K).frame(full[i].image, full[i].points)
              for i in range(3)]
    live, fresh = (OnlineMonitor(cascade, full.T_cam_velo, K=full.K, window=3) for _ in range(2))
    with pytest.raises(DataError, match=r"live/000000: empty scan"):  # a first frame refused fixes no size
        live.push(full[0].image[:300], np.zeros((0, 3), np.float32))
    assert live.image_size is None
    with pytest.raises(ValueError, match=r"indices: expected 2 integers, one per frame"):
        live.update(frames[:2], [0])
    with pytest.raises(ValueError, match=r"indices: expected 2 integers"):
        live.update(frames[:2], [0, "x"])
    got = [live.push(full[0].image, full[0].points)]
    with pytest.raises(DataError, match=r"live/000001: the image is 300x1242 \(height x width\), but K is for "
                                        r"375x1242"):
        live.push(full[1].image[:300], full[1].points)
    with pytest.raises(DataError, match=r"live/000001: empty scan \(no finite points\)"):
        live.push(full[1].image, np.full((5, 3), np.nan, np.float32))
    got += [live.push(full[i].image, full[i].points) for i in (1, 2)]
    want = fresh.update(frames)
    assert [s.position for s in got] == [s.position for s in want] == [0, 1, 2]
    assert [s.warm for s in got] == [s.warm for s in want]
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a.T_filtered, b.T_filtered, atol=1e-5)


def test_an_inverted_initial_calibration_is_said_before_it_is_flagged_as_a_knock_regression(cascade_file, drive,
                                                                                          tmp_path, capsys):
    """An --init holding camera → LiDAR was flagged as a plausible 2.9° / 0.18 m knock, with nothing to say the stored
    transform looks inverted (regnet calibrate and regnet check say so)."""
    init = tmp_path / "inverted.txt"
    np.savetxt(init, np.linalg.inv(open_source(drive).T_cam_velo))
    with pytest.warns(UserWarning, match=r"inverted.txt\): T_cam_velo (points|rolls) the camera"):
        main(["monitor", "--cascade", str(cascade_file), "--data", str(drive), "--init", str(init), "--window", "2",
              "--quiet"])
    capsys.readouterr()



def test_an_initial_calibration_in_cm_and_inverted_is_warned_of_once_each_mounting_first(cascade_file, drive, tmp_path,
                                                                                       capsys):
    """The mounting check and the attitude check of --init come from one calibration_problems call (they were two
    calls, the mounting computed twice): each said once, in that order, with the file named."""
    init = tmp_path / "inverted_cm.txt"
    T = np.linalg.inv(open_source(drive).T_cam_velo)
    T[:3, 3] *= 100
    np.savetxt(init, T)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        main(["monitor", "--cascade", str(cascade_file), "--data", str(drive), "--init", str(init), "--window", "2",
              "--quiet", "--check-frames", "0", "--min-points", "0"])
    said = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    prefix = f"the calibration to monitor ({init}): T_cam_velo "
    assert [m[: len(prefix) + 10] for m in said] == [prefix + "puts the c", prefix + "rolls the "]
    capsys.readouterr()

class UnreadableFrames:
    """``source`` whose frames ``bad`` raise the DataError of an unreadable image."""

    def __init__(self, source, bad: set[int]) -> None:
        self.source, self.bad = source, bad
        self.name, self.K, self.T_cam_velo = source.name, source.K, source.T_cam_velo
        self.image_size = source.image_size

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i):
        if i in self.bad:
            raise DataError(f"{self.name}/{i:010d}.png: unreadable image")
        return self.source[i]


def test_a_bad_frame_before_a_flags_cross_check_has_its_frames_checks_those_since_the_flag(cascade_file, drive):
    """The cross-check scores consecutive frames: a frame that cannot be read ends it with the frames since the flag
    (its positions counted from the frames kept, not the skipped one)."""
    cascade = Cascade.from_yaml(cascade_file)
    source = open_source(drive, crop=cascade.crop)
    status, steps, events = monitor(cascade, UnreadableFrames(source, {3}), source.T_cam_velo, range(8), window=2,
                                    tolerance_deg=0, tolerance_m=0, check_frames=5, quiet=True, batch_size=3)
    assert status == EXIT_FLAGGED and [s.used for s in steps] == [True] * 3 + [False] + [True] * 4
    assert steps[3].problem.endswith("unreadable image") and steps[3].warm
    assert events[0].startswith("DECALIBRATION frame 1 ")
    assert events[1].startswith("  edge alignment of frames 1-2 (after the flag)")
    assert len(events) == 2


def test_a_bad_frame_inside_a_batch_keeps_its_place_regression(cascade_file, drive):
    """With --batch-size 4 the readable frames of a chunk were run before its unreadable one: the skipped frame got
    the position and the state after the chunk (a DECALIBRATION at a frame before the knock), the CSV's positions
    were out of order. Any batch size gives batch size 1's steps."""
    cascade = Cascade.from_yaml(cascade_file)
    source = open_source(drive, crop=cascade.crop)

    T = source.T_cam_velo @ transform_from_params([0.3, 0.0, 0.0, 0.04, 0.0, 0.0])
    runs = {b: list(stream(cascade, UnreadableFrames(source, {1}), T, range(8), window=2, batch_size=b))
            for b in (1, 4, 3)}
    for b, steps in runs.items():
        assert [(s.position, s.index) for s in steps] == [(k, k) for k in range(8)], b
        assert [bool(s.problem) for s in steps] == [False, True] + [False] * 6, b
        for s, s1 in zip(steps, runs[1], strict=True):
            np.testing.assert_allclose(s.T_filtered, s1.T_filtered, atol=1e-6, err_msg=f"batch {b}")
            assert (s.warm, s.exceeded) == (s1.warm, s1.exceeded)
    assert runs[1][1].frame_id == f"{source.name}/1"  # a source without image files: the index


def test_an_unreadable_frame_under_inject_step_is_named_as_in_the_recording(cascade_file, drive, tmp_path, capsys):
    data = tmp_path / drive.parent.name
    shutil.copytree(drive.parent, data)
    (data / drive.name / "image_02" / "data" / "0000000003.png").write_bytes(b"broken")
    main(["monitor", "--cascade", str(cascade_file), "--data", str(data / drive.name), "--window", "1",
          "--inject-step", "5", "0.8", "0", "0", "0.12", "0", "0"])
    out = capsys.readouterr().out
    assert "frame 3 2011_09_26_drive_0001/0000000003: " in out


def test_a_symlinked_csv_leaves_its_partial_file_beside_the_file_it_names_regression(tmp_path):
    """--csv LINK is checked, and written, at the folder of the file the link names; the partial CSV of an
    interrupted run went beside the link, into a folder nothing had checked."""
    from regnet_pl.monitor import partial_csv_path

    (tmp_path / "logs").mkdir()
    (tmp_path / "links").mkdir()
    (tmp_path / "links" / "mon.csv").symlink_to(tmp_path / "logs" / "run1.csv")
    assert partial_csv_path(tmp_path / "links" / "mon.csv") == tmp_path / "logs" / "run1.partial.csv"
    assert partial_csv_path(tmp_path / "mon.csv") == tmp_path / "mon.partial.csv"


class _FixedCascade:
    """A cascade stub whose estimate of each frame is given: ``run_frames`` returns the next ``estimates`` with
    ``points`` LiDAR points in view, so that OnlineMonitor's decision logic is fed exact numbers."""

    def __init__(self, estimates: list[np.ndarray], points: int) -> None:
        self.estimates, self.points = [np.asarray(T, np.float64) for T in estimates], points

    def run_frames(self, frames, T_init, warn=True):
        final = torch.from_numpy(np.stack([self.estimates.pop(0) for _ in frames]))
        return SimpleNamespace(final=final, points_in_view=[self.points] * len(frames))


def _translation(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _fixed_monitor_steps(xs: list[float], points: int = 10**6, **options) -> list:
    """The steps of an OnlineMonitor from T_init = identity on frames whose estimates are translations by −x (so
    that φ̄ = inverse(Ĥ)·H_init is a translation by +x: angle exactly 0°, norm exactly |x|), one frame at a time."""
    online = OnlineMonitor(_FixedCascade([_translation(-x) for x in xs], points), np.eye(4), **options)
    frame = SimpleNamespace(frame_id="f", T_cam_velo=np.eye(4))
    return [online.update([frame])[0] for _ in xs]


def test_the_tolerances_and_the_clear_fraction_are_compared_at_their_exact_bounds():
    """A decalibration is an angle or a norm *above* the tolerance, and a flag clears at *within* the clear
    fraction of both: at exactly 0.5 m of a 0.5 m tolerance no flag; at exactly 0.25 m (clear fraction 0.5) a flag
    clears. Tolerance 0°: an angle of exactly 0 is within it and within its clear fraction."""
    options = {"window": 1, "method": "median", "tolerance_deg": 0.0, "tolerance_m": 0.5, "clear_fraction": 0.5}
    steps = _fixed_monitor_steps([0.5, 0.6, 0.3, 0.25, 0.5], **options)
    assert [s.translation_m for s in steps] == [0.5, 0.6, 0.3, 0.25, 0.5]
    assert [s.angle_deg for s in steps] == [0.0] * 5
    assert [s.beyond for s in steps] == [False, True, False, False, False]
    assert [s.exceeded for s in steps] == [False, True, True, False, False]


def test_a_frame_with_exactly_min_points_in_view_is_used_and_nothing_is_beyond_before_the_warm_up():
    """``min_points`` is the fewest points a used frame may have; before the window is warm an estimate far beyond
    the tolerance is neither flagged nor said to exceed it (the CSV's and the log line's EXCEEDS)."""
    steps = _fixed_monitor_steps([1.0, 1.0, 1.0], points=7, window=3, min_points=7)
    assert [s.used for s in steps] == [True] * 3 and [s.warm for s in steps] == [False, False, True]
    assert [s.beyond for s in steps] == [False, False, True] and [s.exceeded for s in steps] == [False, False, True]
    assert [s.used for s in _fixed_monitor_steps([0.0], points=6, min_points=7)] == [False]


# ---------------------------------------------------------------------------------- oracles from mutation testing


def _decalibrated(params: list[float]) -> np.ndarray:
    """The estimate Ĥ whose φ̄ from H_init = identity is ``params`` (roll, pitch, yaw °, x, y, z m): Ĥ = φ⁻¹."""
    return np.linalg.inv(transform_from_params(params))


def _steps_of(estimates: list[np.ndarray], points: int = 10**6, **options) -> list:
    online = OnlineMonitor(_FixedCascade(estimates, points), np.eye(4), **options)
    frame = SimpleNamespace(frame_id="f", T_cam_velo=np.eye(4))
    return [online.update([frame])[0] for _ in range(len(estimates))]


def test_a_rotation_alone_is_a_decalibration_in_degrees_and_the_norm_is_of_all_three_axes():
    """φ̄ in degrees for every rotation axis; a geodesic angle above the tolerance flags with no translation; the
    translation is the norm of x, y and z (5.025 cm: above 5 cm, though x, y alone are 3.6 cm)."""
    steps = _steps_of([_decalibrated([0.2, -0.3, 0.7, 0, 0, 0]), _decalibrated([0, 0, 0, 0.03, 0.02, 0.035])],
                      window=1, warmup=1, tolerance_deg=0.5, tolerance_m=0.05)
    np.testing.assert_allclose(steps[0].decalibration, [0.2, -0.3, 0.7, 0, 0, 0], atol=1e-9)
    R = transform_from_params([0.2, -0.3, 0.7, 0, 0, 0])[:3, :3]
    assert steps[0].angle_deg == pytest.approx(np.degrees(np.arccos((np.trace(R) - 1) / 2)), abs=1e-9)
    assert steps[0].translation_m == pytest.approx(0, abs=1e-12) and steps[0].beyond and steps[0].exceeded
    assert steps[1].translation_m == pytest.approx(math.sqrt(0.03**2 + 0.02**2 + 0.035**2), abs=1e-12)
    assert steps[1].angle_deg == pytest.approx(0, abs=1e-9) and steps[1].beyond


def test_the_hysteresis_holds_a_rotation_flag_until_within_the_clear_fraction_of_the_angle():
    """Yaw 0.6° flags a 0.5° tolerance; 0.45° (within the tolerance, not within 0.8 of it) holds the flag; 0.39°
    (within 0.4°) clears it; 0.41° stays clear."""
    steps = _steps_of([_decalibrated([0, 0, a, 0, 0, 0]) for a in (0.6, 0.45, 0.39, 0.41)], window=1,
                      tolerance_deg=0.5, tolerance_m=0.05, clear_fraction=0.8)
    assert [s.beyond for s in steps] == [True, False, False, False]
    assert [s.exceeded for s in steps] == [True, True, False, False]


def test_the_window_is_a_sliding_median_or_mean_of_its_last_frames():
    """Translations x 0, 0, 0.9, 0.9 m through a window of 3: the median 0, 0, 0, 0.9; the mean 0, 0, 0.3, 0.6."""
    xs = [0.0, 0.0, 0.9, 0.9]
    median = _fixed_monitor_steps(xs, window=3, method="median", tolerance_m=10)
    mean = _fixed_monitor_steps(xs, window=3, tolerance_m=10)
    assert [s.translation_m for s in median] == pytest.approx([0, 0, 0, 0.9], abs=1e-9)
    assert [s.translation_m for s in mean] == pytest.approx([0, 0, 0.3, 0.6], abs=1e-9)


def test_an_estimate_with_one_non_finite_entry_is_left_out_and_an_unreadable_frame_leaves_the_filter_as_it_was():
    """One NaN entry makes the estimate not finite (left out); a frame that cannot be read (skip) counts neither
    towards the filter nor the warm-up: window 2 over x 0.1, (NaN), (unreadable), 0.3 is the mean of 0.1 and 0.3."""
    bad = _translation(-0.5)
    bad[1, 2] = np.nan
    online = OnlineMonitor(_FixedCascade([_translation(-0.1), bad, _translation(-0.3)], 10**6), np.eye(4),
                           window=2, tolerance_m=10)
    frame = SimpleNamespace(frame_id="f", T_cam_velo=np.eye(4))
    first, broken = online.update([frame])[0], online.update([frame])[0]
    skipped = online.skip("d/0000000002", "d/0000000002.png: unreadable image")
    last = online.update([frame])[0]
    assert (broken.estimate_finite, broken.used, broken.warm) == (False, False, False)
    assert broken.translation_m == pytest.approx(0.1, abs=1e-12)
    assert (skipped.position, skipped.index, skipped.estimate_finite, skipped.used, skipped.points_in_view) == (
        2, 2, True, False, 0)
    assert skipped.translation_m == pytest.approx(0.1, abs=1e-12) and not skipped.warm
    assert (last.position, last.warm) == (3, True) and last.translation_m == pytest.approx(0.2, abs=1e-12)
    assert first.used and np.isnan(skipped.T_true).all()


def test_live_monitor_option_checks_at_their_bounds():
    cascade = _FixedCascade([], 0)
    for ok in ({"min_points": 0}, {"clear_fraction": 1.0}, {"tolerance_deg": 0.0, "tolerance_m": 0.0},
               {"window": 1, "warmup": 1}):
        OnlineMonitor(cascade, np.eye(4), **ok)
    for bad, message in [({"min_points": -1}, r"min_points \(--min-points\) must be >= 0"),
                         ({"clear_fraction": 0.0}, r"clear_fraction \(--clear-fraction\) must be in \(0, 1\]"),
                         ({"clear_fraction": 1.01}, r"must be in \(0, 1\], got 1.01"),
                         ({"tolerance_deg": -0.1}, r"tolerances must be >= 0, got -0.1° / 0.05 m"),
                         ({"tolerance_m": -0.1}, r"tolerances must be >= 0, got 0.5° / -0.1 m"),
                         ({"method": "avg"}, r"method \(--filter\) must be one of")]:
        with pytest.raises(ValueError, match=message):
            OnlineMonitor(cascade, np.eye(4), **bad)
    assert OnlineMonitor(cascade, np.eye(4), window=7).warmup == 7


def test_the_csv_columns_hold_each_steps_fields_in_their_units():
    """One row per step, columns by name: φ̄ in degrees and metres to 6 significant digits, the flag (exceeded),
    beyond, used and estimate_finite apart, points in view as counted, position and index apart."""
    from regnet_pl.monitor import MonitorStep

    step = MonitorStep(position=7, index=12, frame_id="d/0000000012", T_frame=np.eye(4), T_filtered=np.eye(4),
                       T_true=np.eye(4), decalibration=np.array([0.1234567, -1.5e-3, 2.0, 0.0123456, -0.5, 3e-7]),
                       angle_deg=1.23456789, translation_m=0.0654321, warm=True, exceeded=True, estimate_finite=True,
                       points_in_view=4321, used=False, problem="d/0000000012.png: unreadable image", beyond=False)
    (row,) = csv.DictReader(_csv([step]).splitlines())
    assert row == {"position": "7", "index": "12", "frame_id": "d/0000000012", "roll_deg": "0.123457",
                   "pitch_deg": "-0.0015", "yaw_deg": "2", "x_m": "0.0123456", "y_m": "-0.5", "z_m": "3e-07",
                   "angle_deg": "1.23457", "translation_m": "0.0654321", "warm": "1", "exceeded": "1", "beyond": "0",
                   "estimate_finite": "1", "points_in_view": "4321", "used": "0",
                   "problem": "d/0000000012.png: unreadable image"}
    assert list(row) == ["position", "index", "frame_id", *AXES, "angle_deg", "translation_m", "warm", "exceeded",
                         "beyond", "estimate_finite", "points_in_view", "used", "problem"]


def test_the_command_passes_every_option_to_the_monitor_with_the_documented_defaults(cascade_file, drive, tmp_path,
                                                                                     monkeypatch):
    import regnet_pl.monitor as monitor_module

    given = []
    monkeypatch.setattr(monitor_module, "monitor", lambda *args, **kwargs: given.append((args, kwargs)) or (0, [], []))
    base = ["monitor", "--cascade", str(cascade_file), "--data", str(drive)]
    assert main([*base, "--warmup", "2"]) == 0
    defaults = given[-1][1]
    assert {k: defaults[k] for k in ("window", "tolerance_deg", "tolerance_m", "method", "warmup", "batch_size",
                                     "min_points", "clear_fraction", "every", "quiet", "csv_path", "check_frames")} == {
        "window": 20, "tolerance_deg": 0.5, "tolerance_m": 0.05, "method": "mean", "warmup": 2, "batch_size": 1,
        "min_points": 500, "clear_fraction": 0.8, "every": 1, "quiet": False, "csv_path": None, "check_frames": 5}
    log = tmp_path / "mon.csv"
    assert main([*base, "--window", "3", "--filter", "median", "--tolerance-deg", "0.7", "--tolerance-m", "0.07",
                 "--warmup", "4", "--batch-size", "2", "--min-points", "123", "--clear-fraction", "0.6", "--every",
                 "2", "--quiet", "--csv", str(log), "--check-frames", "2", "--max-frames", "6"]) == 0
    args, kwargs = given[-1]
    assert list(args[3]) == list(range(6))
    assert kwargs == {"window": 3, "tolerance_deg": 0.7, "tolerance_m": 0.07, "method": "median", "warmup": 4,
                      "batch_size": 2, "min_points": 123, "clear_fraction": 0.6, "every": 2, "quiet": True,
                      "csv_path": log, "data_hint": drive, "check_frames": 2}


class _FrameList:
    """A recording of tiny frames ``d/<i>``; the frames ``bad`` cannot be read."""

    name = "d"

    def __init__(self, n: int, bad: set[int] = frozenset()) -> None:
        self.n, self.bad = n, bad
        self.K, self.T_cam_velo, self.image_size = np.diag([10.0, 10.0, 1.0]), np.eye(4), (4, 4)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        if i in self.bad:
            raise DataError(f"d/{i}.png: unreadable image")
        from regnet_pl.data.frame import Frame

        return Frame(np.zeros((4, 4, 3), np.uint8), np.ones((5, 4), np.float32), self.K, np.eye(4), f"d/{i}")


@pytest.mark.parametrize("check_frames", [3, 2])
def test_a_flags_cross_check_scores_the_frames_from_it_under_the_filtered_estimate(monkeypatch, capsys, check_frames):
    """Window 2 over x 0, 0.2, 0.3, (unreadable), 0, 0, 0.3, 0.4, 0.5 m: flags at frames 1 and 6, back within at 5.
    Each check scores the frames from its flag on (until the unreadable frame, or check_frames of them) under the
    filtered estimate after the last of them (not that frame's own), at the first expert's min_depth."""
    import regnet_pl.monitor as monitor_module

    scored = []

    def compare_alignment(frames, calibrations, min_depth):
        scored.append(([f.frame_id for f in frames], calibrations["estimate"][0, 3], min_depth))
        return {"initial": 0.2, "estimate": 0.3, "change": 0.5, "estimate_higher_on": len(frames),
                "frames": len(frames), "verdict": "better"}

    monkeypatch.setattr(monitor_module, "compare_alignment", compare_alignment)
    xs = [0, 0.2, 0.3, 0, 0, 0.3, 0.4, 0.5]  # the readable frames' estimates
    cascade = _FixedCascade([_translation(-x) for x in xs], 10**6)
    cascade.experts = [SimpleNamespace(preprocessing=SimpleNamespace(min_depth=1.3))]
    status, steps, events = monitor(cascade, _FrameList(9, {3}), np.eye(4), range(9), window=2, warmup=1,
                                    check_frames=check_frames)
    assert status == EXIT_FLAGGED
    assert [s.exceeded for s in steps] == [False, True, True, True, True, False, True, True, True]
    if check_frames == 3:  # the first check ends at the unreadable frame, the second has its 3 frames
        assert scored == [(["d/1", "d/2"], pytest.approx(-0.25), 1.3),
                          (["d/6", "d/7", "d/8"], pytest.approx(-0.45), 1.3)]
    else:
        assert scored == [(["d/1", "d/2"], pytest.approx(-0.25), 1.3), (["d/6", "d/7"], pytest.approx(-0.35), 1.3)]
    assert [e.split(" (")[0] for e in events] == [
        "DECALIBRATION frame 1", "  edge alignment of frames 1-2", "back within tolerance at frame 5",
        "DECALIBRATION frame 6", f"  edge alignment of frames 6-{5 + check_frames}"]
    out, err = capsys.readouterr()
    assert "9 frames, " in out and "; 2 decalibration(s) flagged" in out
    assert "filtered over the last 2 frames used)" in out
    assert "warning: 1 of 9 frames could not be read" in err and "fewer than" not in err and "not finite" not in err


def test_an_interrupt_before_the_first_frame_leaves_no_partial_csv(tmp_path):
    class Stopped(_FrameList):
        def __getitem__(self, i):
            raise KeyboardInterrupt

    cascade = _FixedCascade([], 10**6)
    cascade.experts = [SimpleNamespace(preprocessing=SimpleNamespace(min_depth=1.3))]
    with pytest.raises(KeyboardInterrupt):
        monitor(cascade, Stopped(4), np.eye(4), range(4), window=1, csv_path=tmp_path / "mon.csv", quiet=True)
    assert list(tmp_path.iterdir()) == []


def test_a_recording_is_refused_only_when_none_of_its_first_max_warmup_10_frames_can_be_read():
    """12 frames with a window of 2: the first 9 unreadable and the 10th readable is monitored on (its frames
    after the 9 bad ones are used); the first 10 unreadable is refused; the same with one readable frame among
    the first 10 is monitored on, whatever the batch size; 4 frames all unreadable are refused."""
    cascade = _FixedCascade([], 10**6)
    cascade.experts = [SimpleNamespace(preprocessing=SimpleNamespace(min_depth=1.3))]

    def run(bad, batch_size=1, n=12):
        cascade.estimates = [np.eye(4)] * n
        return list(stream(cascade, _FrameList(n, bad), np.eye(4), range(n), window=2, batch_size=batch_size))

    steps = run(set(range(9)))
    assert [s.used for s in steps] == [False] * 9 + [True] * 3 and steps[-1].warm
    with pytest.raises(DataError, match=r"d/9.png: unreadable image"):
        run(set(range(10)))
    for batch_size in (1, 5, 12):
        steps = run({0, *range(2, 12)}, batch_size)
        assert [s.used for s in steps] == [False, True] + [False] * 10, batch_size
    # a recording shorter than that: refused at its last frame
    with pytest.raises(DataError, match=r"d/3.png: unreadable image"):
        run(set(range(4)), n=4)


def test_the_last_selected_frame_may_take_the_injected_step_and_a_short_recording_is_refused_before_the_stream(
        cascade_file, drive, capsys):
    base = ["monitor", "--cascade", str(cascade_file), "--data", str(drive), "--window", "1", "--quiet"]
    assert main([*base, "--max-frames", "4", "--inject-step", "3", "1", "0", "0", "0.1", "0", "0"]) in (0, 3)
    assert "injected step at frame 3; " in capsys.readouterr().out
    # a warm-up of exactly the frames selected can flag (at the last); one more is refused before any frame is run
    assert main([*base, "--warmup", "8", "--tolerance-deg", "0", "--tolerance-m", "0"]) == EXIT_FLAGGED
    assert "DECALIBRATION frame 7 " in capsys.readouterr().err
    assert main([*base, "--warmup", "9"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "8 frame(s) selected, fewer than the warm-up of 9" in err
