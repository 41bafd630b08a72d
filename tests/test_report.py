"""What ``regnet evaluate`` draws and logs: every figure gets the estimates of the right pass, frame, stage and
sequence, in degrees and metres, against the right truth (float64 oracles written here, from the definitions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from oracles import pose_params, transform

import regnet_pl.report as report
from regnet_pl.data.frame import Frame
from regnet_pl.protocol import ProtocolRun


def _angle_deg(E: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))


class Captured:
    """Stands in for :mod:`regnet_pl.plots`: records what each figure was given, writes nothing."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: dict[str, list[tuple]] = {}
        for name in ("plot_error_vs_magnitude", "plot_filtered_boxplots", "plot_sequence_distribution",
                     "draw_overlays"):
            monkeypatch.setattr(report.plots, name, self._record(name))

    def _record(self, name: str):
        def record(*args, **kwargs):
            self.calls.setdefault(name, []).append((args, kwargs))
            return next(a for a in args if isinstance(a, Path))
        return record


def _run_with_filtered(rng: np.random.Generator):
    """P = 2 passes over F = 3 frames of 2 sequences (frames 0-1, frame 2) of two rigs, 2 stages, every (pass,
    frame, stage) estimate different, and a P×Q×(S+1) filtered estimate per (pass, sequence, stage)."""
    P, F, S1 = 2, 3, 3
    truths = [transform(rng.normal(0, [3, 3, 3, 0.3, 0.3, 0.3])) for _ in range(2)]
    T_gt = np.stack([truths[0], truths[0], truths[1]])
    phis = np.stack([transform(rng.normal(0, [8, 8, 8, 0.8, 0.8, 0.8])) for _ in range(P)])
    T = np.empty((P, F, S1, 4, 4))
    for p in range(P):
        for f in range(F):
            T[p, f, 0] = T_gt[f] @ phis[p]  # H_init = H_gt · φ_p
            for k, spread in ((1, 2.0), (2, 0.5)):
                T[p, f, k] = T_gt[f] @ transform(rng.normal(0, [spread] * 3 + [spread / 10] * 3))
    T_f = np.empty((P, 2, S1, 4, 4))
    for p in range(P):
        for q in range(2):
            T_f[p, q, 0] = truths[q] @ phis[p]
            for k in (1, 2):
                T_f[p, q, k] = truths[q] @ transform(rng.normal(0, [1.0] * 3 + [0.1] * 3))
    image = np.zeros((4, 6, 3), np.uint8)
    frames = [Frame(image, np.zeros((1, 4), np.float32), np.eye(3), T_gt[i], f"drive/{i:04d}") for i in range(F)]
    fig5_init, fig5_gt = T[:, :, 0].reshape(-1, 4, 4), np.broadcast_to(T_gt, (P, F, 4, 4)).reshape(-1, 4, 4)
    fig5_est = np.stack([g @ transform(rng.normal(0, [1.5] * 3 + [0.15] * 3)) for g in fig5_gt])
    run = ProtocolRun(torch.from_numpy(T), torch.from_numpy(T_gt), torch.tensor([0, 0, 1]), np.array([1.0, 2.0]),
                      torch.from_numpy(phis), [("e1", 20.0, 1.5), ("e2", 10.0, 1.0)],
                      {"e1": torch.from_numpy(fig5_est)}, torch.from_numpy(fig5_init),
                      torch.from_numpy(fig5_gt.copy()), [(2, frames[2]), (0, frames[0])], 1.0)
    return run, (torch.from_numpy(T_f), torch.from_numpy(np.stack(truths)))


def test_make_plots_gives_each_figure_the_right_pass_frame_stage_and_units(monkeypatch, tmp_path):
    """Fig. 5 (init and each expert alone against the truth), Fig. 7's boxplots (the last stage's filtered
    residuals per pass and sequence, ° and m), Fig. 7's pass-0 distribution (sequence 0's per-frame φ̂ =
    inverse(Ĥ)·H_init of the last stage, the true φ_0 and the filtered φ̂), and each overlay (pass 0's stages of
    that frame, its own truth, errors in ° and cm, the expert's min_depth)."""
    rng = np.random.default_rng(7)
    run, filtered = _run_with_filtered(rng)
    T, T_gt, phis = run.T.numpy(), run.T_gt.numpy(), run.phis.numpy()
    T_f, truths = (x.numpy() for x in filtered)
    plots = Captured(monkeypatch)
    files = report.make_plots(run, filtered, tmp_path, min_depth=2.5)
    assert [f.name for f in files] == ["fig5_error_vs_initial_decalibration.png", "fig7_filtered_errors.png",
                                       "fig7_pass0_estimates.png", "overlay_drive_0002.png", "overlay_drive_0000.png"]

    ((initial, errors, _), _), = plots.calls["plot_error_vs_magnitude"]
    residuals = [np.linalg.inv(g) @ t for g, t in zip(run.single_expert_gt.numpy(), run.single_expert_init.numpy(),
                                                       strict=True)]
    np.testing.assert_allclose(initial["angle_deg"], [_angle_deg(E) for E in residuals], atol=1e-9, rtol=0)
    np.testing.assert_allclose(initial["translation_m"], [np.linalg.norm(E[:3, 3]) for E in residuals], atol=1e-12,
                               rtol=0)
    alone = [np.linalg.inv(g) @ t for g, t in zip(run.single_expert_gt.numpy(), run.single_expert["e1"].numpy(),
                                                  strict=True)]
    assert list(errors) == ["e1"]
    np.testing.assert_allclose(errors["e1"]["angle_deg"], [_angle_deg(E) for E in alone], atol=1e-9, rtol=0)
    np.testing.assert_allclose(errors["e1"]["translation_m"], [np.linalg.norm(E[:3, 3]) for E in alone],
                               atol=1e-12, rtol=0)

    ((signed, _, title), _), = plots.calls["plot_filtered_boxplots"]
    expected = [pose_params(np.linalg.inv(truths[q]) @ T_f[p, q, -1]) for p in range(2) for q in range(2)]
    np.testing.assert_allclose(signed, expected, atol=1e-9, rtol=0)
    assert title == "Filtered errors after 2 stage(s), 2 passes × 2 estimates"

    ((estimates, truth, filtered_phi, _, title), _), = plots.calls["plot_sequence_distribution"]
    H_init = T[0, 0, 0]  # pass 0's, sequence 0's
    np.testing.assert_allclose(estimates, [pose_params(np.linalg.inv(T[0, f, -1]) @ H_init) for f in (0, 1)],
                               atol=1e-9, rtol=0)
    np.testing.assert_allclose(truth, pose_params(phis[0]), atol=1e-9, rtol=0)
    np.testing.assert_allclose(filtered_phi, pose_params(np.linalg.inv(T_f[0, 0, -1]) @ H_init), atol=1e-9, rtol=0)
    assert title == "Pass 0: estimated decalibrations over 2 frames"

    overlays = plots.calls["draw_overlays"]
    assert len(overlays) == 2
    for ((_, _, _, stages, labels, _), kwargs), i in zip(overlays, (2, 0), strict=True):
        assert kwargs == {"min_depth": 2.5}
        np.testing.assert_array_equal(np.stack(stages), np.concatenate([T[0, i], T_gt[i][None]]))
        err = [np.linalg.inv(T_gt[i]) @ T[0, i, k] for k in range(3)]
        assert labels == [f"{name}: {_angle_deg(E):.2f} deg, {100 * np.linalg.norm(E[:3, 3]):.1f} cm"
                          for name, E in zip(("initial", "stage 1 e1", "stage 2 e2"), err, strict=True)] + \
            ["ground truth"]


def _summary(seed: float) -> dict[str, float]:
    """A stage's statistics with distinct values (what error_stats returns, a few of its keys)."""
    return {"angle_deg_mean": seed, "translation_m_median": seed / 10, "success_1deg_2.5cm": seed / 100, "count": 6}


def test_log_to_mlflow_logs_every_stage_and_mode_at_its_step(tmp_path):
    """The evaluation's MLflow run: eval/single/* and eval/filtered/* of every stage at step = stage index (count
    left out), eval/time_ms_per_frame for stages 1…S only, the per-method times at step 0, a baseline's
    kept-start counts, each RegNet stage's live channels at its stage, the swapped-image stages, and the params
    that tell runs apart (filter "none", cascade.f "unused" for euler_range, ranges as °/m)."""
    from mlflow import MlflowClient

    stages = [{"index": k, "name": n, "time_ms_per_frame": t, "single": _summary(10.0 + k),
               "filtered": _summary(20.0 + k)} for k, (n, t) in enumerate((("initial", 0.0), ("e1", 3.0), ("e2", 4.0)))]
    swapped = [{"index": k, "single": _summary(30.0 + k), "filtered": None} for k in range(3)]
    experts = [{"source": f"e{i}.ckpt", "sha256": f"h{i}", "fit_run_id": f"r{i}", "representation": "euler_range",
                "f": 100.0, "max_rotation_deg": rot, "max_translation_m": trans}
               for i, (rot, trans) in enumerate(((20.0, 1.5), (2.0, 0.2)), 1)]
    results = {
        "method": "cascade", "filter": None, "device": "cpu", "batch_size": 4, "refine": None,
        "cascade": {"file": "c.yaml", "name": "tiny", "sha256": "abc", "experts": experts},
        "baseline": {"method": "edge", "window": 10, "search": {}, "kept_start": {"single": 2, "joint": 1}},
        "perturbations": {"file": "p.csv", "sha256": "def", "passes": 2},
        "data": {"sequences": [{"name": "d", "folder": "f"}], "frames": 3},
        "time": {"wall_s": 9.0, "cascade_ms_per_frame": 7.0, "baseline_prepare_ms_per_frame": None,
                 "baseline_joint_ms_per_frame": 1.5},
        "stages": stages, "image_swap": {"stages": swapped},
        "live_channels": [{"stage": 1, "name": "e1", "rgb": 0.5, "depth": 0.75},
                          {"stage": 2, "name": "e2", "rgb": 0.0, "depth": 0.25}],
    }
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    run_id = report.log_to_mlflow(results, [], [], uri, "test-report")
    client = MlflowClient(uri)

    def history(key: str) -> dict[int, float]:
        return {m.step: m.value for m in client.get_metric_history(run_id, key)}

    for mode, base in (("single", 10.0), ("filtered", 20.0)):
        assert history(f"eval/{mode}/angle_deg_mean") == {k: base + k for k in range(3)}
        assert history(f"eval/{mode}/translation_m_median") == pytest.approx({k: (base + k) / 10 for k in range(3)})
        assert history(f"eval/{mode}/success_1deg_2.5cm") == pytest.approx({k: (base + k) / 100 for k in range(3)})
    assert history("eval/time_ms_per_frame") == {1: 3.0, 2: 4.0}
    assert history("eval/swapped_images/single/angle_deg_mean") == {k: 30.0 + k for k in range(3)}
    assert history("eval/rgb_live_channels") == {1: 0.5, 2: 0.0}
    assert history("eval/depth_live_channels") == {1: 0.75, 2: 0.25}
    metrics = client.get_run(run_id).data.metrics
    assert {k: metrics[k] for k in ("eval/cascade_ms_per_frame", "eval/baseline_joint_ms_per_frame",
                                    "eval/baseline_kept_start/single", "eval/baseline_kept_start/joint")} == {
        "eval/cascade_ms_per_frame": 7.0, "eval/baseline_joint_ms_per_frame": 1.5,
        "eval/baseline_kept_start/single": 2.0, "eval/baseline_kept_start/joint": 1.0}
    assert not any(k.endswith("count") or k.startswith("eval/swapped_images/filtered") or "wall_s" in k
                   or "prepare_ms" in k for k in metrics)
    params = client.get_run(run_id).data.params
    assert {k: params[k] for k in ("filter", "cascade.f", "cascade.ranges", "cascade.stages", "baseline.window",
                                   "cascade.checkpoints_sha256")} == {
        "filter": "none", "cascade.f": "unused", "cascade.ranges": "20deg_1.5m, 2deg_0.2m", "cascade.stages": "2",
        "baseline.window": "10", "cascade.checkpoints_sha256": "h1, h2"}
    assert client.get_run(run_id).info.status == "FINISHED"


def _row_stats(count: int) -> dict[str, float]:
    """Every key print_tables reads, with the given estimate count."""
    keys = [f"{c}_{s}" for c in ("angle_deg", "translation_m", "roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")
            for s in ("mean", "median")]
    return dict.fromkeys(keys, 0.5) | {"success_1deg_2.5cm": 0.25, "success_2deg_5cm": 0.5, "count": count}


def test_print_tables_titles_count_each_modes_estimates_and_stage_0_has_no_time():
    """The single-shot table counts P·F estimates, the filtered one P·Q (one per pass and sequence), each from its
    own row; stage 0 (H_init, no network) shows no ms/frame rather than 0.00."""
    from rich.console import Console

    stages = [{"index": k, "name": n, "time_ms_per_frame": t, "single": _row_stats(12), "filtered": _row_stats(4)}
              for k, (n, t) in enumerate((("initial", 0.0), ("e1", 2.5)))]
    results = {"filter": "median", "perturbations": {"passes": 2}, "time": {"baseline_joint_ms_per_frame": None},
               "cascade": {"name": "tiny"}, "refine": None, "stages": stages}
    console = Console(record=True, force_terminal=True, width=200)
    report.print_tables(results, console)
    text = console.export_text()
    assert "tiny: single-shot, 12 estimates, 2 passes" in text
    assert "tiny: temporally filtered (median over each sequence), 4 estimates, 2 passes" in text
    rows = [[c.strip() for c in line.split("│")[1:-1]] for line in text.splitlines() if " initial " in line]
    assert len(rows) == 2 and all(row[0] == "0" and row[-1] == "" for row in rows)
