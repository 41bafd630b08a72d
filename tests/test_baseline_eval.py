"""`regnet evaluate --method edge|mi` and `--refine edge`: the classical baselines under the paper's protocol,
in windows of frames (regnet_pl.baselines.protocol), with the cascade's JSON, table and MLflow run."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from regnet_pl import cli
from regnet_pl.baselines import REFINE_SEARCH, SearchConfig
from regnet_pl.baselines.protocol import run_windows, split_windows
from regnet_pl.data.decalibration import read_perturbations
from regnet_pl.data.rig import open_source
from regnet_pl.evaluation import evaluate_baseline, main
from regnet_pl.geometry import params_to_se3
from regnet_pl.protocol import error_stats

REPO = Path(__file__).resolve().parents[1]
PERTURBATIONS = REPO / "conf" / "perturbations"
SYNTHETIC_DRIVE = "2011_09_26/2011_09_26_drive_{:04d}_sync"


def kitti_drive(root: Path) -> str:
    return str(root / "2011_09_26" / "2011_09_26_drive_unknown_sync")


def key_sets(results: dict) -> dict[str, set[str]]:
    """The JSON's keys that every --method must share: top level (but ``mlflow``, there when logged), time,
    stages and their statistics."""
    stage = results["stages"][-1]
    return {"top": set(results) - {"mlflow"}, "time": set(results["time"]), "stage": set(stage),
            "single": set(stage["single"]), "filtered": set(stage["filtered"])}


@pytest.fixture(scope="module")
def refined(tmp_path_factory, smoke_expert_ckpt, tiny_synthetic_root) -> dict:
    """`--method cascade --refine edge` of the smoke expert on both tiny synthetic drives, 2 passes at ±2°."""
    tmp = tmp_path_factory.mktemp("refine")
    cascade = tmp / "cascade.yaml"
    cascade.write_text(f"name: smoke\nexperts:\n  - {smoke_expert_ckpt}\n")
    out = tmp / "results.json"
    rc = main(["--cascade", str(cascade), "--refine", "edge", "--data", str(tiny_synthetic_root / "2011_09_26/*_sync"),
               "--perturbations", str(PERTURBATIONS / "synthetic_test_2deg_0.2m.csv"), "--passes", "2",
               "--out", str(out), "--no-mlflow", "--quiet"])
    assert rc == 0
    return json.loads(out.read_text())


def test_windows_are_balanced_runs_of_consecutive_frames():
    windows = split_windows([23, 0, 10, 3], 10)
    assert [(w.sequence, len(w.frames)) for w in windows] == [(0, 8), (0, 8), (0, 7), (2, 10), (3, 3)]
    assert [w.frames.start for w in windows] == [0, 8, 16, 23, 33] and [w.index for w in windows] == [0, 1, 2, 3, 4]
    assert [len(w.frames) for w in split_windows([5], 1)] == [1] * 5
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="window must be a positive number of frames"):
            split_windows([5], bad)


def test_edge_on_the_kitti_sample_reduces_the_error_like_the_cascade_reports(kitti_sample_root, refined, tmp_path,
                                                                             capsys):
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "edge.json"
    csv = PERTURBATIONS / "kitti_test_2deg_0.2m.csv"  # ±2° / ±0.2 m, where the method is meant to work
    rc = main(["--method", "edge", "--data", kitti_drive(kitti_sample_root), "--perturbations", str(csv),
               "--passes", "2", "--out", str(out), "--tracking-uri", uri, "--experiment", "test-baselines",
               "--quiet"])
    assert rc == 0
    results = json.loads(out.read_text())
    printed = capsys.readouterr().out
    assert "edge: single-shot, 20 estimates, 2 passes" in printed
    assert "edge: joint estimate over windows of <= 10 frames" in printed
    assert key_sets(results) == key_sets(refined)
    assert results["method"] == "edge" and results["cascade"] is None and results["filter"] == "joint"
    assert results["baseline"]["window"] == 10 and results["baseline"]["kept_start"] == {"single": 0, "joint": 0}
    initial, final = results["stages"]
    assert [initial["name"], final["name"]] == ["initial", "edge"]
    # 10 frames × 2 passes: every frame scored on its own and with its window's (here: the sequence's) estimate
    assert initial["single"]["count"] == final["filtered"]["count"] == 20
    eye = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    init = error_stats(eye @ read_perturbations(csv)[:2], eye)
    assert initial["filtered"]["angle_deg_mean"] == pytest.approx(init["angle_deg_mean"], rel=1e-6)
    # measured 1.90° → 0.31°, 18.5 → 2.6 cm (joint); the single-frame estimates 0.49°, 11.2 cm
    for key in ("angle_deg_mean", "translation_m_mean"):
        assert final["filtered"][key] < 0.5 * initial["filtered"][key], key
    assert final["single"]["angle_deg_mean"] < initial["single"]["angle_deg_mean"]
    assert final["time_ms_per_frame"] > 0 and results["time"]["baseline_prepare_ms_per_frame"] > 0
    assert results["time"]["baseline_joint_ms_per_frame"] > 0 and results["time"]["cascade_ms_per_frame"] is None
    # regression: estimates that kept their start were in the JSON only, and their rows read as results
    from rich.console import Console

    from regnet_pl.report import print_tables

    results["baseline"]["kept_start"] = {"single": 3, "joint": 1}
    console = Console(record=True, force_terminal=True, width=150)
    print_tables(results, console)
    assert "edge kept the start (found nothing better) of 3 single, 1 joint estimates" in console.export_text()
    assert {"fig5_error_vs_initial_decalibration.png", "fig7_filtered_errors.png"} <= {
        Path(p).name for p in results["plots"]}

    run = MlflowClient(uri).get_run(results["mlflow"]["run_id"])
    assert run.info.status == "FINISHED" and run.info.run_name == "evaluate edge"
    assert run.data.params["method"] == "edge" and run.data.params["baseline.window"] == "10"
    assert "cascade.file" not in run.data.params
    # regression: the joint estimates' time, the filtered row's cost, was in the JSON only
    assert run.data.metrics["eval/baseline_joint_ms_per_frame"] == pytest.approx(
        results["time"]["baseline_joint_ms_per_frame"])
    history = MlflowClient(uri).get_metric_history(run.info.run_id, "eval/filtered/angle_deg_mean")
    assert {m.step: m.value for m in history} == pytest.approx({0: initial["filtered"]["angle_deg_mean"],
                                                                1: final["filtered"]["angle_deg_mean"]})


def test_cascade_with_edge_refinement_adds_a_stage(refined):
    names = [s["name"] for s in refined["stages"]]
    assert len(names) == 3 and names[0] == "initial" and names[-1] == "refine_edge"
    assert refined["refine"]["method"] == "edge" and refined["refine"]["search"] == asdict(REFINE_SEARCH)
    assert refined["baseline"] is None and refined["filter"] == "median"
    # single: 2 passes × 6 frames, each refined on its own; filtered: 2 passes × 2 sequences, as the cascade's
    for stage in refined["stages"]:
        assert stage["single"]["count"] == 12 and stage["filtered"]["count"] == 4
    cascade, refine = refined["stages"][1:]
    # the smoke expert barely moves H_init (measured 1.37° / 21.7 cm filtered); edge alignment from there:
    # 0.48° / 5.6 cm
    for key in ("angle_deg_mean", "translation_m_mean"):
        assert refine["filtered"][key] < 0.7 * cascade["filtered"][key], key
    assert refine["time_ms_per_frame"] > 0 and refined["time"]["baseline_joint_ms_per_frame"] > 0
    assert refined["time"]["cascade_ms_per_frame"] > 0


def test_mi_with_a_small_search_writes_the_results(tiny_synthetic_root, tmp_path):
    out = tmp_path / "mi.json"
    search = SearchConfig(rotation_step_deg=0.5, translation_step_m=0.05, min_rotation_step_deg=0.25,
                          min_translation_step_m=0.025, fine=None)
    results = evaluate_baseline("mi", [str(tiny_synthetic_root / SYNTHETIC_DRIVE.format(1))],
                                PERTURBATIONS / "synthetic_test_2deg_0.2m.csv", passes=1, search=search, out=out,
                                tracking_uri=None, progress=False, max_points=4_000)
    assert json.loads(out.read_text())["stages"] == results["stages"]
    assert results["baseline"]["options"] == {"max_points": 4000} and results["baseline"]["search"]["fine"] is None
    initial, final = results["stages"]
    assert final["name"] == "mi" and final["single"]["count"] == 3
    # measured 1.31° / 22.6 cm → 0.10° / 2.0 cm (joint over the drive's 3 frames)
    for key in ("angle_deg_mean", "translation_m_mean"):
        assert final["filtered"][key] < 0.5 * initial["filtered"][key], key


def test_mi_single_estimates_do_not_depend_on_the_window_regression(tiny_synthetic_root):
    """MI scaled reflectance by its percentile over the whole window, so a frame's single-shot estimate moved
    with --window (1.31° → 0.0619° at --window 1, 0.0580° at 3), while docs/baselines.md calls it every frame
    calibrated on its own."""
    search = SearchConfig(rotation_step_deg=0.5, translation_step_m=0.05, min_rotation_step_deg=0.25,
                          min_translation_step_m=0.025, fine=None)
    source = open_source(tiny_synthetic_root / SYNTHETIC_DRIVE.format(1))
    start = torch.from_numpy(source.T_cam_velo) @ params_to_se3(torch.tensor([1.0, -1, 0.5, 0.1, 0, -0.1],
                                                                              dtype=torch.float64))

    def run(window: int) -> torch.Tensor:
        return run_windows("mi", [source], lambda w, f: (start.expand(1, len(f), 4, 4), start[None]), passes=1,
                           window=window, search=search, progress=False, max_points=4_000).T_single

    torch.testing.assert_close(run(1), run(3), rtol=0, atol=0)


@pytest.mark.slow
def test_mi_through_the_cli_with_its_default_search(tiny_synthetic_root, tmp_path):
    out = tmp_path / "mi.json"  # ~30 s: 4 estimates of ~6 s
    rc = main(["--method", "mi", "--data", str(tiny_synthetic_root / SYNTHETIC_DRIVE.format(1)), "--perturbations",
               str(PERTURBATIONS / "synthetic_test_2deg_0.2m.csv"), "--passes", "1", "--out", str(out),
               "--no-mlflow", "--quiet"])
    assert rc == 0
    initial, final = json.loads(out.read_text())["stages"]
    assert final["filtered"]["angle_deg_mean"] < 0.5 * initial["filtered"]["angle_deg_mean"]


def test_an_estimate_with_nothing_in_view_keeps_its_start(tiny_synthetic_root):
    source = open_source(tiny_synthetic_root / SYNTHETIC_DRIVE.format(1))
    # the scan a kilometre behind the camera: no LiDAR depth edge near the image
    behind = torch.from_numpy(source.T_cam_velo) @ params_to_se3(torch.tensor([0, 0, 0, 0, 0, -1000.0],
                                                                               dtype=torch.float64))
    run = run_windows("edge", [source], lambda w, frames: (behind.expand(1, len(frames), 4, 4), behind[None]),
                      passes=1, progress=False)
    assert run.kept_start == {"single": 3, "joint": 1}
    torch.testing.assert_close(run.joint_per_frame(), behind.expand(1, 3, 4, 4))
    torch.testing.assert_close(run.T_single, behind.expand(1, 3, 4, 4))


def test_a_scan_of_one_point_keeps_its_start_instead_of_stopping_the_run_regression(tiny_synthetic_root, tmp_path):
    """A frame whose scan held a single point stopped the whole edge run (every earlier window's work lost) with
    "points: expected N×3 or N×4 with N >= 2", naming no file."""
    import shutil

    drive = tmp_path / SYNTHETIC_DRIVE.format(1)  # the date folder's calibration files beside it
    shutil.copytree(tiny_synthetic_root / SYNTHETIC_DRIVE.format(1).split("/")[0], drive.parent)
    scan = sorted((drive / "velodyne_points" / "data").glob("*.bin"))[1]
    points = np.fromfile(scan, np.float32).reshape(-1, 4)
    points[points[:, 0] > 5][:1].tofile(scan)  # one point ahead of the car (in front of the camera)
    source = open_source(drive)
    T = torch.from_numpy(source.T_cam_velo)
    run = run_windows("edge", [source], lambda w, frames: (T.expand(1, len(frames), 4, 4), T[None]), passes=1,
                      search=REFINE_SEARCH, progress=False)
    assert run.kept_start == {"single": 1, "joint": 0}  # that frame alone; the window has the others' edges
    torch.testing.assert_close(run.T_single[0, 1], T)


@pytest.mark.parametrize(("args", "message"), [
    (["--method", "mi", "--refine", "edge"], "--refine refines a cascade's estimates: it needs --method cascade, "
                                             "not --method mi"),
    (["--cascade", "c.yaml", "--refine", "sift"], "--refine: unknown method 'sift'; expected one of ['edge']"),
    (["--cascade", "c.yaml", "--refine", "edge", "--filter", "none"], "needs --filter median or mean, not none"),
    (["--method", "edge", "--window", "0"], "--window must be a positive number of frames, got 0"),
    (["--cascade", "c.yaml", "--refine", "edge", "--window", "-1"], "--window must be a positive number"),
    ([], "--cascade FILE is required with --method cascade"),
    (["--method", "edge", "--cascade", "c.yaml"], "--cascade names the cascade of --method cascade"),
    (["--method", "edge", "--filter", "mean"], "--filter is the cascade's"),
    # regression: both were accepted and ignored
    (["--cascade", "c.yaml", "--window", "3"], "--window sets the frames of a baseline's or a refinement's"),
    (["--method", "edge", "--batch-size", "8"], "--batch-size sets the frames of a cascade's batch: it needs"),
])
def test_bad_option_combinations_fail_in_one_line_before_loading_anything(args, message, tmp_path, capsys):
    # neither the cascade file nor the data exist: the options are checked first
    rc = cli.main(["evaluate", *args, "--data", str(tmp_path / "none"), "--perturbations", str(tmp_path / "x.csv"),
                   "--no-mlflow"])
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("regnet evaluate: error: ") and err.count("\n") == 1


def test_a_refinement_starts_from_the_last_cascade_stage_and_its_filtered_estimate(monkeypatch):
    """refine_cascade's starts: each frame from its last-stage estimate, each window from its sequence's last-stage
    filtered estimate (a method that keeps its start gives them back as the new stage), not from H_init."""
    from types import SimpleNamespace

    import regnet_pl.evaluation as evaluation
    from regnet_pl.baselines.protocol import split_windows
    from regnet_pl.geometry import params_to_se3
    from regnet_pl.protocol import ProtocolRun

    P, F = 2, 4
    rng = np.random.default_rng(5)
    T = params_to_se3(torch.from_numpy(rng.normal(0, 0.1, (P, F, 3, 6)))).double()  # 2 cascade stages
    T_f = params_to_se3(torch.from_numpy(rng.normal(0, 0.1, (P, 2, 3, 6)))).double()
    run = ProtocolRun(T, torch.eye(4, dtype=torch.float64).expand(F, 4, 4), torch.tensor([0, 0, 1, 1]),
                      np.array([1.0, 1.0]), T[:, 0, 0], [("a", None, None), ("b", None, None)], {},
                      torch.empty(0, 4, 4), torch.empty(0, 4, 4), [], 1.0)

    def keeps_its_start(method, sources, starts, passes, window, search, progress, desc=None, device=None):
        windows = split_windows([len(s) for s in sources], window)
        got = [starts(w, [None] * len(w.frames)) for w in windows]
        return SimpleNamespace(T_single=torch.cat([g[0] for g in got], 1), windows=windows, wall_seconds=0.0,
                               T_joint=torch.stack([g[1] for g in got], 1), seconds={"single": 0.0})

    monkeypatch.setattr(evaluation, "run_windows", keeps_its_start)
    refined, (T_filtered, _), _ = evaluation.refine_cascade(run, (T_f, torch.eye(4).expand(2, 4, 4)), [[0, 1], [2, 3]],
                                                            "edge", 2, "median", None)
    torch.testing.assert_close(refined.T[:, :, 3], T[:, :, 2], rtol=0, atol=0)
    torch.testing.assert_close(T_filtered[:, :, 3], T_f[:, :, 2], rtol=0, atol=1e-12)


def _oracle_params(T: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw rad, x, y, z m) of a 4×4 with R = Rz·Ry·Rx (|pitch| < 90°), independent of geometry."""
    R = T[:3, :3]
    return np.array([np.arctan2(R[2, 1], R[2, 2]), np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])),
                     np.arctan2(R[1, 0], R[0, 0]), *T[:3, 3]])


def _oracle_transform(p: np.ndarray) -> np.ndarray:
    """4×4 of (roll, pitch, yaw rad, x, y, z m), R = Rz·Ry·Rx."""
    (cr, cp, cy), (sr, sp, sy) = np.cos(p[:3]), np.sin(p[:3])
    T = np.eye(4)
    T[:3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) \
        @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    T[:3, 3] = p[3:]
    return T


def test_a_refinements_windows_are_combined_per_sequence_by_the_filter_relative_to_h_init(monkeypatch):
    """refine_cascade's filtered row: the joint estimates Ĥ_w of a sequence's windows are combined by --filter
    relative to the sequence's H_init (stage 0, not the last cascade stage): φ̂_w = inverse(Ĥ_w)·H_init, the
    per-parameter median φ̄, Ĥ = H_init·inverse(φ̄). Three windows per sequence, so the median is one of them and
    differs from the mean."""
    from types import SimpleNamespace

    import regnet_pl.evaluation as evaluation
    from regnet_pl.protocol import ProtocolRun

    P, F, rng = 2, 6, np.random.default_rng(8)
    sequence = [0, 0, 0, 1, 1, 1]
    H_init = params_to_se3(torch.from_numpy(rng.normal(0, 0.2, (P, 2, 6))))  # per pass and sequence
    T = params_to_se3(torch.from_numpy(rng.normal(0, 0.1, (P, F, 3, 6))))  # 2 cascade stages
    T[:, :, 0] = H_init[:, sequence]
    T_f = params_to_se3(torch.from_numpy(rng.normal(0, 0.1, (P, 2, 3, 6))))
    run = ProtocolRun(T, torch.eye(4, dtype=torch.float64).expand(F, 4, 4), torch.tensor(sequence),
                      np.array([1.0, 1.0]), H_init[:, 0], [("a", None, None), ("b", None, None)], {},
                      torch.empty(0, 4, 4), torch.empty(0, 4, 4), [], 1.0)
    T_joint = params_to_se3(torch.from_numpy(rng.normal(0, [0.1] * 3 + [0.3] * 3, (P, F, 6))))

    def joint_estimates(method, sources, starts, passes, window, search, progress, desc=None, device=None):
        windows = split_windows([len(s) for s in sources], window)
        assert len(windows) == F  # one frame per window: three per sequence
        return SimpleNamespace(T_single=T[:, :, -1], windows=windows, wall_seconds=0.0, T_joint=T_joint,
                               seconds={"single": 0.0})

    monkeypatch.setattr(evaluation, "run_windows", joint_estimates)
    _, (T_filtered, _), _ = evaluation.refine_cascade(run, (T_f, torch.eye(4).expand(2, 4, 4)), [[0, 1, 2], [3, 4, 5]],
                                                      "edge", 1, "median", None)
    assert T_filtered.shape == (P, 2, 4, 4, 4)
    for p in range(P):
        for q in range(2):
            H = H_init[p, q].numpy()
            phis = [_oracle_params(np.linalg.inv(T_joint[p, w].numpy()) @ H) for w in range(3 * q, 3 * q + 3)]
            expected = H @ np.linalg.inv(_oracle_transform(np.median(phis, axis=0)))
            np.testing.assert_allclose(T_filtered[p, q, 3].numpy(), expected, atol=1e-9, rtol=0)


def test_a_baseline_starts_every_frame_and_window_from_h_gt_times_phi(monkeypatch):
    """run_baseline: pass p starts frame f from H_init = H_gt,f · φ_p (φ acts in the LiDAR frame, on the right) and
    each window from its sequence's H_gt · φ_p; the run's stage 0 and Fig. 5's init are those H_init and its
    "filtered" row every frame's window estimate. Two rigs, so a truth paired with the wrong frame shows; a method
    that keeps its start makes every estimate its start."""
    from types import SimpleNamespace

    import regnet_pl.baselines.protocol as windows_module
    import regnet_pl.evaluation as evaluation

    fake = SimpleNamespace(prepare=lambda method, frames: list(frames),
                           estimate=lambda method, frames, T_init, search, **o: SimpleNamespace(T_hat=T_init.numpy()))
    monkeypatch.setattr(windows_module, "baselines", fake)
    rng = np.random.default_rng(4)
    truths = [_oracle_transform(rng.normal(0, [0.3] * 3 + [1.0] * 3)) for _ in range(2)]
    phis = np.stack([_oracle_transform(rng.normal(0, [0.2] * 3 + [0.5] * 3)) for _ in range(2)])
    sources = [[SimpleNamespace(T_cam_velo=truths[0])] * 3, [SimpleNamespace(T_cam_velo=truths[1])] * 2]
    run, (T_filtered, gts), _ = evaluation.run_baseline("stub", sources, torch.from_numpy(phis), window=2,
                                                        progress=False)
    T_gt = np.stack([truths[0]] * 3 + [truths[1]] * 2)
    H_init = np.einsum("fij,pjk->pfik", T_gt, phis)  # H_gt,f · φ_p
    np.testing.assert_allclose(run.T[:, :, 0].numpy(), H_init, atol=1e-12, rtol=0)
    np.testing.assert_allclose(run.T[:, :, 1].numpy(), H_init, atol=1e-12, rtol=0)  # kept their start
    np.testing.assert_allclose(run.T_gt.numpy(), T_gt, atol=0, rtol=0)
    np.testing.assert_allclose(run.single_expert_init.numpy(), H_init.reshape(-1, 4, 4), atol=1e-12, rtol=0)
    np.testing.assert_allclose(run.single_expert_gt.numpy(), np.broadcast_to(T_gt, (2, 5, 4, 4)).reshape(-1, 4, 4),
                               atol=0, rtol=0)
    # windows [0, 1], [2], [3, 4]: each from its sequence's truth, every frame scored with its window's estimate
    np.testing.assert_allclose(T_filtered[:, :, 1].numpy(), H_init, atol=1e-12, rtol=0)
    np.testing.assert_allclose(T_filtered[:, :, 0].numpy(), H_init, atol=1e-12, rtol=0)
    np.testing.assert_allclose(gts.numpy(), T_gt, atol=0, rtol=0)
    assert not np.allclose(np.einsum("pij,fjk->pfik", phis, T_gt), H_init, atol=1e-3)  # the order shows


def test_each_frame_starts_from_its_own_start_and_gets_its_own_windows_joint_estimate(monkeypatch):
    """run_windows with a method that keeps its start: frame i's single estimate is its own start (not its window's
    first frame's), and joint_per_frame gives every frame the joint estimate of its window (not of its sequence)."""
    from types import SimpleNamespace

    import regnet_pl.baselines.protocol as windows_module
    from regnet_pl.geometry import params_to_se3

    fake = SimpleNamespace(prepare=lambda method, frames: list(frames),
                           estimate=lambda method, frames, T_init, search, **o: SimpleNamespace(T_hat=T_init.numpy()))
    monkeypatch.setattr(windows_module, "baselines", fake)
    P, lengths = 2, (5, 3)
    starts_single = params_to_se3(torch.from_numpy(np.random.default_rng(2).normal(0, 0.1, (P, 8, 6)))).double()
    starts_joint = params_to_se3(torch.from_numpy(np.random.default_rng(3).normal(0, 0.1, (P, 5, 6)))).double()

    def starts(w, frames):
        return starts_single[:, w.frames.start:w.frames.stop], starts_joint[:, w.index]

    sources = [[SimpleNamespace(T_cam_velo=np.eye(4))] * n for n in lengths]
    run = windows_module.run_windows("stub", sources, starts, P, window=2, progress=False)
    assert [(w.sequence, list(w.frames)) for w in run.windows] == [(0, [0, 1]), (0, [2, 3]), (0, [4]), (1, [5, 6]),
                                                                   (1, [7])]
    torch.testing.assert_close(run.T_single, starts_single, rtol=0, atol=0)
    torch.testing.assert_close(run.joint_per_frame(), starts_joint[:, [0, 0, 1, 1, 2, 3, 3, 4]], rtol=0, atol=0)


@pytest.mark.parametrize("out", ["config", "split"])
def test_out_over_the_data_config_or_its_split_is_refused_regression(tiny_synthetic_root, tmp_path, capsys, out):
    """`--data test.yaml --out test.yaml` (or its data.split file) replaced the config the drives were read from
    with the results JSON; the cascade's files, the perturbations and the drives were protected, not these."""
    split = tmp_path / "split.yaml"
    split.write_text(f"root: {tiny_synthetic_root}\ntest:\n  - date: \"2011_09_26\"\n    drives: [\"0002\"]\n")
    config = tmp_path / "test.yaml"
    config.write_text(f"data:\n  root: {tiny_synthetic_root}\n  split: {split}\n")
    target = {"config": config, "split": split}[out]
    before = target.read_bytes()
    rc = cli.main(["evaluate", "--method", "edge", "--data", str(config), "--perturbations",
                   str(PERTURBATIONS / "synthetic_test_2deg_0.2m.csv"), "--passes", "1", "--window", "3", "--out",
                   str(target), "--no-mlflow", "--quiet"])
    assert rc == 2 and f"--out {target}: is the input file" in capsys.readouterr().err
    assert target.read_bytes() == before


def test_run_windows_bookkeeping_per_frame_window_and_kind(monkeypatch):
    """run_windows with a stub method: each frame's own T_gt and sequence index, the first ``overlay_frames`` frames
    across windows, seconds summed per kind (the stub's single estimates take 20 ms, its joint ones no time, its
    preparation 10 ms per window), and a run over no frame refused."""
    import time as clock
    from types import SimpleNamespace

    import regnet_pl.baselines.protocol as windows_module
    from regnet_pl.data.frame import DataError
    from regnet_pl.geometry import params_to_se3

    def estimate(method, frames, T_init, search, **options):
        if len(frames) == 1:
            clock.sleep(0.02)
        return SimpleNamespace(T_hat=T_init.numpy())

    def prepare(method, frames):
        clock.sleep(0.01)
        return list(frames)

    monkeypatch.setattr(windows_module, "baselines", SimpleNamespace(prepare=prepare, estimate=estimate))
    T = params_to_se3(torch.from_numpy(np.random.default_rng(7).normal(0, 0.1, (6, 6)))).double()
    sources = [[SimpleNamespace(T_cam_velo=T[i].numpy()) for i in range(4)],
               [SimpleNamespace(T_cam_velo=T[i].numpy()) for i in range(4, 6)]]
    I4 = torch.eye(4, dtype=torch.float64)

    def starts(w, frames):
        return I4.expand(1, len(frames), 4, 4), I4[None]

    run = windows_module.run_windows("stub", sources, starts, 1, window=2, progress=False, overlay_frames=3)
    torch.testing.assert_close(run.T_gt, T, rtol=0, atol=0)
    assert run.sequence.tolist() == [0, 0, 0, 0, 1, 1]
    assert [i for i, _ in run.overlay_frames] == [0, 1, 2] and run.overlay_frames[2][1] is sources[0][2]
    assert run.seconds["single"] >= 6 * 0.02 and run.seconds["prepare"] >= 3 * 0.01
    assert run.seconds["joint"] < run.seconds["single"] / 2
    with pytest.raises(DataError, match="hold no frames"):
        windows_module.run_windows("stub", [[]], starts, 1, progress=False)


def test_run_windows_times_each_prepare_and_estimate_once_within_its_wall_clock(monkeypatch):
    """With a clock that ticks one second per reading, every timed call takes exactly 1 s: ``prepare`` once per
    window, a single estimate per pass and frame, a joint one per pass and window, all inside ``wall_seconds``."""
    from itertools import count
    from types import SimpleNamespace

    import regnet_pl.baselines.protocol as windows_module

    ticks = count()
    monkeypatch.setattr(windows_module, "time", SimpleNamespace(perf_counter=lambda: float(next(ticks))))
    fake = SimpleNamespace(prepare=lambda method, frames: list(frames),
                           estimate=lambda method, frames, T_init, search, **o: SimpleNamespace(T_hat=T_init.numpy()))
    monkeypatch.setattr(windows_module, "baselines", fake)
    sources = [[SimpleNamespace(T_cam_velo=np.eye(4))] * n for n in (5, 3)]  # windows of 2: 3 + 2 = 5 windows
    I4 = torch.eye(4, dtype=torch.float64)
    P, F, W = 2, 8, 5
    run = windows_module.run_windows("stub", sources, lambda w, f: (I4.expand(P, len(f), 4, 4), I4.expand(P, 4, 4)),
                                     P, window=2, progress=False)
    assert run.seconds == {"prepare": float(W), "single": float(P * F), "joint": float(P * W)}
    assert run.wall_seconds >= sum(run.seconds.values())
