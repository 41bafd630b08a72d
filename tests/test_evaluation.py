"""`regnet evaluate` end to end on a tiny synthetic drive with a quickly trained expert, its JSON and MLflow
run, the protocol's bookkeeping, clear errors, and the shipped perturbation files."""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from oracles import pose_params, transform

from regnet_pl.data.decalibration import fixed_decalibrations, read_perturbations, write_perturbations
from regnet_pl.evaluation import main
from regnet_pl.geometry import params_to_se3
from regnet_pl.metrics import COMPONENTS
from regnet_pl.protocol import SUCCESS, error_stats, falls_stage_by_stage

REPO = Path(__file__).resolve().parents[1]
DRIVE = "2011_09_26/2011_09_26_drive_{:04d}_sync"


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    """A 2×3-frame synthetic set and an expert trained for 3 steps through the LightningCLI (smoke config)."""
    from regnet_pl.data.synthetic import generate
    from regnet_pl.training import run_lightning_cli

    root = tmp_path_factory.mktemp("eval")
    data = root / "data"
    generate(data, drives=2, frames=3, seed=0, progress=False)
    ckpt_dir = root / "ckpt"
    run_lightning_cli(["fit", "--config", str(REPO / "conf" / "smoke.yaml"), f"--data.root={data}",
                       f"--checkpoint.dirpath={ckpt_dir}", "--trainer.logger=false",
                       ])
    cascade = root / "cascade.yaml"
    cascade.write_text(f"name: tiny\nrepresentation: dual_quaternion\nexperts:\n"
                       f"  - {ckpt_dir / 'last.ckpt'}\n"
                       f"  - name: again\n    checkpoint: {ckpt_dir / 'last.ckpt'}\n")
    return {"root": root, "data": data, "cascade": cascade, "ckpt": ckpt_dir / "last.ckpt"}


def test_evaluate_writes_every_field_and_an_mlflow_run(trained, tmp_path, monkeypatch, capsys):
    from mlflow import MlflowClient

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "results.json"
    csv = REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv"
    rc = main(["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)),
               "--perturbations", str(csv), "--passes", "3", "--filter", "median", "--out", str(out),
               "--tracking-uri", uri, "--experiment", "test-eval", "--batch-size", "2", "--quiet"])
    assert rc == 0
    results = json.loads(out.read_text())
    assert results["perturbations"]["passes"] == 3 and results["perturbations"]["rows"] == 100
    assert results["data"]["frames"] == 3 and results["filter"] == "median"
    stages = results["stages"]
    assert [s["name"] for s in stages] == ["initial", "20deg_1.5m", "again"]
    expected = {f"{c}_{s}" for c in COMPONENTS for s in ("mean", "median")}
    expected |= {n for n, _, _ in SUCCESS} | {"count"} | {f"{c}_bias" for c in COMPONENTS[:6]}
    expected |= {"rotation_axis_mean_deg", "translation_axis_mean_m"}
    for s in stages:
        assert set(s["single"]) == expected and set(s["filtered"]) == expected
        assert s["single"]["count"] == 9 and s["filtered"]["count"] == 3
        assert s["time_ms_per_frame"] >= 0
    final = stages[-1]["filtered"]
    printed = capsys.readouterr().out
    assert (f"final stage, filtered: the paper's measure (mean of the per-axis errors) "
            f"{final['rotation_axis_mean_deg']:.3f}° / {100 * final['translation_axis_mean_m']:.2f} cm (the paper: "
            "0.28° / 6 cm") in printed
    # regression: the last line gave the geodesic angle / translation norm (about twice the paper's measure) as
    # "mean", and people compared it with 0.28° / 6 cm
    assert (f"final (filtered): {final['angle_deg_mean']:.3f}° / {100 * final['translation_m_mean']:.2f} cm mean "
            f"geodesic angle / translation norm; {final['rotation_axis_mean_deg']:.3f}° / "
            f"{100 * final['translation_axis_mean_m']:.2f} cm mean of the per-axis errors (the paper's measure)") \
        in printed
    # stage 0 is H_init = H_gt·φ: its errors are those of the CSV's decalibrations
    phis = read_perturbations(csv)[:3]
    eye = torch.eye(4, dtype=torch.float64).expand(3, 4, 4)
    init = error_stats(eye @ phis, eye)
    assert stages[0]["filtered"]["angle_deg_mean"] == pytest.approx(init["angle_deg_mean"], rel=1e-6)
    assert stages[0]["single"]["translation_m_median"] == pytest.approx(init["translation_m_median"],
                                                                        rel=1e-6)

    plots = {Path(p).name for p in results["plots"]}
    assert {"fig5_error_vs_initial_decalibration.png", "fig7_filtered_errors.png",
            "fig7_pass0_estimates.png"} <= plots
    assert sum(p.startswith("overlay_") for p in plots) == 3
    assert all(Path(p).is_file() for p in results["plots"])

    client = MlflowClient(uri)
    run = client.get_run(results["mlflow"]["run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.params["perturbations.file"] == str(csv)
    assert run.data.params["cascade.file"] == str(trained["cascade"])
    # regression: evaluations of other representations could not be told apart in one experiment
    assert run.info.run_name == "evaluate tiny dual_quaternion"
    assert {k: run.data.params[k] for k in ("cascade.representation", "cascade.f", "cascade.ranges",
                                            "cascade.stages", "data.folders")} == {
        "cascade.representation": "dual_quaternion", "cascade.f": "100", "cascade.ranges": "20deg_1.5m, 20deg_1.5m",
        "cascade.stages": "2", "data.folders": str(trained["data"] / DRIVE.format(2))}
    history = client.get_metric_history(run.info.run_id, "eval/filtered/angle_deg_mean")
    assert sorted(m.step for m in history) == [0, 1, 2]
    times = client.get_metric_history(run.info.run_id, "eval/time_ms_per_frame")
    assert sorted(m.step for m in times) == [1, 2]  # regression: stage 0 (no network) was logged as 0.0 ms
    # regression: only the last stage's time was the run's, not the whole cascade's, which baselines compare with
    assert run.data.metrics["eval/cascade_ms_per_frame"] == pytest.approx(results["time"]["cascade_ms_per_frame"])
    assert {m.step: m.value for m in history}[2] == pytest.approx(stages[2]["filtered"]["angle_deg_mean"])
    assert "eval/single/success_1deg_2.5cm" in run.data.metrics
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "plots")}
    assert "plots/fig5_error_vs_initial_decalibration.png" in artifacts and len(artifacts) == len(plots)
    inputs = {a.path for a in client.list_artifacts(run.info.run_id, "inputs")}
    assert inputs == {"inputs/cascade.yaml", "inputs/synthetic_test_20deg_1.5m.csv"}
    assert "results.json" in {a.path for a in client.list_artifacts(run.info.run_id)}
    # regression: the artifact held "run_id": null, the --out file the run's id; now they are the same file
    (tmp_path / "artifact").mkdir()
    logged = Path(client.download_artifacts(run.info.run_id, "results.json", str(tmp_path / "artifact")))
    assert json.loads(logged.read_text()) == results and results["mlflow"]["run_id"] == run.info.run_id


CROP = (370, 1224)


def _expected_stats(residuals: np.ndarray) -> dict[str, float]:
    """The statistics of N×4×4 residuals inverse(H_gt)·Ĥ, computed here from their definitions."""
    signed = np.stack([pose_params(E) for E in residuals])
    cos = (np.trace(residuals[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    errors = dict(zip(COMPONENTS[:6], np.abs(signed).T, strict=True))
    errors["angle_deg"] = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    errors["translation_m"] = np.linalg.norm(residuals[:, :3, 3], axis=1)
    stats = {f"{c}_{f.__name__}": float(f(errors[c])) for c in COMPONENTS for f in (np.mean, np.median)}
    stats |= {f"{c}_bias": float(b) for c, b in zip(COMPONENTS[:6], signed.mean(axis=0), strict=True)}
    stats["rotation_axis_mean_deg"] = float(np.mean([errors[c].mean() for c in COMPONENTS[:3]]))
    stats["translation_axis_mean_m"] = float(np.mean([errors[c].mean() for c in COMPONENTS[3:6]]))
    for name, angle, translation in SUCCESS:
        stats[name] = float(np.mean((errors["angle_deg"] < angle) & (errors["translation_m"] < translation)))
    return stats | {"count": len(residuals)}


class ResidualOracle:
    """An expert that knows the true calibration H and leaves the residual inverse(H)·Ĥ = ``residuals[i]``
    (4×4) on the i-th frame it is given: φ̂ = inverse(residual) · inverse(H) · T for the projection T."""

    def __init__(self, truth: np.ndarray, residuals: list[np.ndarray], projected: list[torch.Tensor]) -> None:
        from regnet_pl.cascade import Preprocessing

        self.truth = torch.from_numpy(truth)
        self.residuals = torch.from_numpy(np.stack(residuals))
        self.projected, self.seen = projected, 0
        self.hparams = {"input_size": Preprocessing(CROP, 0.2, 3, 1.0).network_size(CROP)}

    def predict_phi(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        T = self.projected[-1]
        E = self.residuals[self.seen : self.seen + len(T)]
        self.seen += len(T)
        return torch.linalg.inv(E) @ torch.linalg.inv(self.truth) @ T


def test_protocol_stores_and_summarizes_every_stage_pass_and_frame(tiny_synthetic_root, monkeypatch):
    """Two oracle stages with known, different residuals on every (pass, frame): 4 passes × 2 sequences × 3
    frames, so that a stage read for another, or a pass/frame or frame/sequence mix-up, changes the numbers;
    the single-shot statistics and the median filter's estimates are computed here from the residuals."""
    import regnet_pl.cascade as cascade_module
    from regnet_pl.cascade import Cascade, Expert, Preprocessing
    from regnet_pl.data.rig import open_source
    from regnet_pl.protocol import filtered_estimates, run_protocol, summarize

    sources = [open_source(tiny_synthetic_root / DRIVE.format(d), crop=CROP) for d in (1, 2)]
    H = sources[0].T_cam_velo
    assert np.array_equal(sources[1].T_cam_velo, H)  # one rig: one truth for the oracle
    P, F, sequence = 4, 6, np.array([0, 0, 0, 1, 1, 1])
    phis = fixed_decalibrations(P, 20, 1.5, seed=5)
    rng = np.random.default_rng(3)
    # E[k][p, f]: the residual after stage k (stage 0: H_init = H·φ_p); stage 2 nearer the truth
    E = [np.broadcast_to(phis.numpy()[:, None], (P, F, 4, 4))]
    for scale in ([1.0] * 3 + [0.03] * 3, [0.3] * 3 + [0.01] * 3):
        E.append(np.stack([[transform(rng.normal(0, scale)) for _ in range(F)] for _ in range(P)]))
    projected: list[torch.Tensor] = []
    real = cascade_module.project_inverse_depth

    def spy(points, K, T, *args, **kwargs):
        projected.append(T.detach().clone().cpu())
        return real(points, K, T, *args, **kwargs)

    monkeypatch.setattr(cascade_module, "project_inverse_depth", spy)
    # the protocol prepares each sequence's frames once and runs every pass on them, stage after stage: the
    # k-th oracle sees sequence 0's frames of pass 0, 1, …, then sequence 1's
    order = [(p, f) for q in (0, 1) for p in range(P) for f in np.flatnonzero(sequence == q)]
    oracles = [ResidualOracle(H, [E[k][p, f] for p, f in order], projected) for k in (1, 2)]
    cascade = Cascade([Expert.from_model(o, Preprocessing(CROP, 0.2, 3, 1.0), name=f"oracle{k}")
                       for k, o in enumerate(oracles, 1)])
    run = run_protocol(cascade, sources, phis, batch_size=8, progress=False, fig5_items=0)
    assert [o.seen for o in oracles] == [P * F, P * F]
    assert run.T.shape == (P, F, 3, 4, 4) and run.sequence.tolist() == sequence.tolist()
    # not to 1e-12: the rig's rotation (KITTI's R_rect_00) is orthonormal only to ~5e-8, and the protocol inverts
    # transforms as rigid ones
    np.testing.assert_allclose(run.T.numpy(), H @ np.stack(E, axis=2), atol=1e-6, rtol=0)

    T_filtered, gts = filtered_estimates(run, "median")
    assert T_filtered.shape == (P, 2, 3, 4, 4)
    np.testing.assert_allclose(gts.numpy(), np.stack([H, H]), atol=0, rtol=0)
    # the median filter: φ̂_i = inverse(Ĥ_i)·H_init = inverse(E_i)·φ_p, per-parameter median over the
    # sequence's frames, Ĥ = H_init·inverse(φ̄): residual φ_p·inverse(φ̄)
    filtered = np.empty((3, P, 2, 4, 4))
    for k in range(3):
        for p in range(P):
            phi_p = phis[p].numpy()
            for q in (0, 1):
                estimates = [pose_params(np.linalg.inv(E[k][p, f]) @ phi_p) for f in np.flatnonzero(sequence == q)]
                filtered[k, p, q] = phi_p @ np.linalg.inv(transform(np.median(estimates, axis=0)))
    np.testing.assert_allclose(T_filtered.numpy(), H @ filtered.transpose(1, 2, 0, 3, 4), atol=1e-6, rtol=0)

    stages = summarize(run, (T_filtered, gts))
    assert [s["name"] for s in stages] == ["initial", "oracle1", "oracle2"]
    for k, stage in enumerate(stages):
        for mode, residuals in (("single", E[k].reshape(-1, 4, 4)), ("filtered", filtered[k].reshape(-1, 4, 4))):
            expected = _expected_stats(residuals)
            assert set(stage[mode]) == set(expected)
            for key, value in expected.items():
                assert stage[mode][key] == pytest.approx(value, rel=1e-6, abs=1e-6), (k, mode, key)
    # the residuals are such that every stage differs, so a stage read for another cannot pass
    assert len({s["single"]["angle_deg_mean"] for s in stages}) == 3
    assert 0 < stages[1]["single"]["success_2deg_5cm"] < stages[2]["single"]["success_2deg_5cm"]
    assert stages[1]["filtered"]["angle_deg_mean"] < stages[1]["single"]["angle_deg_mean"]


class FixedPhi:
    """An expert that answers the same φ̂ (4×4) for every frame."""

    def __init__(self, phi: np.ndarray) -> None:
        from regnet_pl.cascade import Preprocessing

        self.phi = torch.from_numpy(phi)
        self.hparams = {"input_size": Preprocessing(CROP, 0.2, 3, 1.0).network_size(CROP)}

    def predict_phi(self, image: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        return self.phi.expand(len(image), 4, 4)


def test_protocol_sums_each_stages_seconds_and_runs_each_expert_alone_on_each_passs_h_init(tiny_synthetic_root,
                                                                                          monkeypatch):
    """Mutation testing: the stages' seconds summed in reverse order, Fig. 5's experts all run on pass 0's H_init,
    more items than fig5_items, a batch_size of 0 (a bare "range() arg 3 must not be zero") or sources of no frames
    went unnoticed."""
    from regnet_pl.cascade import Cascade, CascadeResult, Expert, Preprocessing
    from regnet_pl.data.frame import DataError
    from regnet_pl.data.rig import open_source
    from regnet_pl.protocol import run_protocol

    sources = [open_source(tiny_synthetic_root / DRIVE.format(d), crop=CROP) for d in (1, 2)]
    H = torch.from_numpy(sources[0].T_cam_velo)
    rng = np.random.default_rng(4)
    A = [transform(rng.normal(0, [2, 2, 2, 0.1, 0.1, 0.1])) for _ in range(2)]
    cascade = Cascade([Expert.from_model(FixedPhi(a), Preprocessing(CROP, 0.2, 3, 1.0), name=f"e{k}")
                       for k, a in enumerate(A)])
    real = Cascade.run_prepared

    def clocked(self, batch, T_init):  # stage k of the whole cascade takes 10^k s per call; a subset 100 s
        result = real(self, batch, T_init)
        whole = len(self) == len(cascade)
        return CascadeResult(result.T, result.phi, [10.0**k if whole else 100.0 for k in range(len(self))],
                             result.stage_names)

    monkeypatch.setattr(Cascade, "run_prepared", clocked)
    phis = fixed_decalibrations(3, 20, 1.5, seed=5)
    # batches of 3 frames: the first holds 2 passes of 3 of the 7 items; the second has room for none
    run = run_protocol(cascade, sources, phis, batch_size=3, progress=False, fig5_items=7, overlay_frames=0)
    calls = len(phis) * 2  # passes × batches
    np.testing.assert_array_equal(run.seconds, [calls * 1.0, calls * 10.0])
    init = torch.stack([H @ phis[0]] * 3 + [H @ phis[1]] * 3)
    torch.testing.assert_close(run.single_expert_init, init, rtol=0, atol=1e-12)
    torch.testing.assert_close(run.single_expert_gt, H.expand(6, 4, 4), rtol=0, atol=0)
    for k, a in enumerate(A):  # each expert alone: Ĥ = H_init · inverse(φ̂)
        torch.testing.assert_close(run.single_expert[f"e{k}"], init @ torch.from_numpy(np.linalg.inv(a)),
                                   rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="batch_size must be >= 1, got 0"):
        run_protocol(cascade, sources, phis, batch_size=0, progress=False)
    with pytest.raises(DataError, match="the test sequences hold no frames"):
        run_protocol(cascade, [[]], phis, progress=False)  # a source of no frames
    # the overlay plots' frames, kept across batches of 2: each with its own index into the run's frames
    run = run_protocol(cascade, sources, phis[:1], batch_size=2, progress=False, fig5_items=0, overlay_frames=3)
    assert [i for i, _ in run.overlay_frames] == [0, 1, 2]
    for i, frame in run.overlay_frames:
        assert np.array_equal(frame.image, sources[0][i].image)


def test_filtered_estimates_take_each_sequences_own_truth_and_h_init():
    """Mutation testing: every sequence filtered against the first frame's truth, or from another frame's H_init,
    went unnoticed while all test drives shared one calibration. Two sequences of two frames, their own truths."""
    from regnet_pl.filtering import filter_estimates
    from regnet_pl.protocol import ProtocolRun, filtered_estimates

    rng = np.random.default_rng(8)
    P, sequence = 2, torch.tensor([0, 0, 1, 1])
    H = np.stack([transform(rng.normal(0, [5, 5, 5, 0.5, 0.5, 0.5]))] * 2 + [transform(rng.normal(0, 5, 6))] * 2)
    init = np.stack([[H[f] @ transform(rng.normal(0, 5, 6)) for f in range(4)] for _ in range(P)])
    init[:, 1], init[:, 3] = init[:, 0], init[:, 2]  # one H_init per pass and sequence, as in the protocol
    est = np.stack([[H[f] @ transform(rng.normal(0, 1, 6)) for f in range(4)] for _ in range(P)])
    T = torch.from_numpy(np.stack([init, est], axis=2))  # P×F×2×4×4
    run = ProtocolRun(T, torch.from_numpy(H), sequence, np.zeros(1), torch.zeros(P, 4, 4), [("e", None, None)],
                      {}, torch.empty(0, 4, 4), torch.empty(0, 4, 4), [], 0.0)
    T_f, gts = filtered_estimates(run, "median")
    torch.testing.assert_close(gts, torch.from_numpy(H[[0, 2]]), rtol=0, atol=0)
    for q, frames in enumerate(([0, 1], [2, 3])):
        T_ref = T[:, frames[0], 0][:, None].expand(P, 2, 4, 4)
        torch.testing.assert_close(T_f[:, q], filter_estimates(T[:, frames].transpose(1, 2), T_ref, "median"))


def test_a_cascade_of_one_range_twice_evaluates_with_a_stage_number_per_name_regression(trained, tmp_path,
                                                                                        monkeypatch):
    """Stages are keyed by name: two unnamed experts of one range crashed in the plots, after the tables."""
    monkeypatch.chdir(tmp_path)
    cascade = tmp_path / "twice.yaml"
    cascade.write_text(f"name: twice\nexperts:\n  - {trained['ckpt']}\n  - {trained['ckpt']}\n")
    out = tmp_path / "results.json"
    csv = REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv"
    assert main(["--cascade", str(cascade), "--data", str(trained["data"] / DRIVE.format(2)), "--perturbations",
                 str(csv), "--passes", "2", "--out", str(out), "--tracking-uri",
                 f"sqlite:///{tmp_path / 'mlflow.db'}", "--quiet"]) == 0
    stages = json.loads(out.read_text())["stages"]
    assert [s["name"] for s in stages] == ["initial", "20deg_1.5m_stage1", "20deg_1.5m_stage2"]
    assert (tmp_path / "results_plots" / "fig5_error_vs_initial_decalibration.png").is_file()


def test_decalibrations_beyond_the_first_experts_range_warn_regression(trained, tmp_path, monkeypatch):
    """A ±5° expert given the ±20° file (or a CSV in cm) ran without a word."""
    monkeypatch.chdir(tmp_path)
    wide = tmp_path / "wide.csv"
    write_perturbations(wide, fixed_decalibrations(4, 30.0, 1.5, seed=0))
    args = ["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)), "--passes", "1",
            "--quiet", "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}", "--perturbations"]
    with pytest.warns(UserWarning, match=r"wide.csv: its decalibrations reach ±[0-9.]+° / ±[0-9.]+ m, beyond the "
                                         r"first expert's range ±20° / ±1.5 m"):
        assert main([*args, str(wide)]) == 0
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*beyond the first expert's range")
        assert main([*args, str(REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv")]) == 0


def test_results_are_kept_when_logging_to_mlflow_fails_at_the_end_regression(trained, tmp_path, monkeypatch,
                                                                             capsys):
    """MLflow was logged before --out was written: a tracking server lost during an hour of evaluation lost the
    results too, with a traceback."""
    from mlflow.exceptions import MlflowException

    import regnet_pl.evaluation as evaluation

    def lost(*args, **kwargs):
        raise MlflowException("API request to http://user:secret@mlflow:5000 failed\nmore")

    monkeypatch.setattr(evaluation, "check_tracking_uri", lambda uri, **kw: None)  # the server answered at the start
    monkeypatch.setattr(evaluation, "log_to_mlflow", lost)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "results.json"
    rc = main(["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)),
               "--perturbations", str(REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv"),
               "--passes", "1", "--out", str(out), "--tracking-uri", "http://user:secret@mlflow:5000",
               "--batch-size", "2", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "regnet evaluate: error: logging to MLflow at http://user:***@mlflow:5000 failed" in err
    assert f"the results are in {out}" in err and "secret" not in err
    results = json.loads(out.read_text())
    assert results["mlflow"]["run_id"] is None and "MlflowException" in results["mlflow"]["error"]
    assert results["mlflow"]["tracking_uri"] == "http://user:***@mlflow:5000"
    assert all(Path(p).is_file() for p in results["plots"])


def test_results_json_and_the_mlflow_run_record_the_version_commit_and_libraries_regression(trained, tmp_path,
                                                                                          monkeypatch):
    """results.json and the evaluation's MLflow run named no git commit, no uncommitted changes, no library versions."""
    from mlflow import MlflowClient

    from regnet_pl.tracking import provenance, provenance_tags

    monkeypatch.chdir(tmp_path)
    uri, out = f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "results.json"
    assert main(["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)),
                 "--perturbations", str(REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv"),
                 "--passes", "1", "--out", str(out), "--tracking-uri", uri, "--quiet"]) == 0
    results = json.loads(out.read_text())
    assert results["provenance"] == provenance()
    tags = MlflowClient(uri).get_run(results["mlflow"]["run_id"]).data.tags
    assert provenance_tags().items() <= tags.items()


def test_results_name_each_experts_checkpoint_by_its_sha256_and_fit_run_regression(trained, tmp_path, monkeypatch):
    """The records named the cascade's weights by path alone (cascade.sha256 hashes only the YAML): two cascades
    of other weights under the same paths left the same results.json and MLflow params."""
    from mlflow import MlflowClient

    from regnet_pl.data.files import sha256_file
    from regnet_pl.tracking import MLFLOW_RUN_KEY

    monkeypatch.chdir(tmp_path)
    ckpt, cascade = tmp_path / "expert.ckpt", tmp_path / "cascade.yaml"
    cascade.write_text(f"name: same\nexperts:\n  - {ckpt}\n")
    state = torch.load(trained["ckpt"], map_location="cpu", weights_only=True)
    state[MLFLOW_RUN_KEY] = {"run_id": "fit-one", "experiment": "regnet"}
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    recorded = []
    for run_id in ("fit-one", "fit-two"):  # other weights, written by another fit, under the same path
        state[MLFLOW_RUN_KEY]["run_id"] = run_id
        next(iter(state["state_dict"].values())).add_(0.5)
        torch.save(state, ckpt)
        out = tmp_path / f"{run_id}.json"
        assert main(["--cascade", str(cascade), "--data", str(trained["data"] / DRIVE.format(2)), "--perturbations",
                     str(REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv"), "--passes", "1",
                     "--out", str(out), "--tracking-uri", uri, "--quiet"]) == 0
        results = json.loads(out.read_text())
        (expert,) = results["cascade"]["experts"]
        digest = hashlib.sha256(ckpt.read_bytes()).hexdigest()
        assert expert["sha256"] == digest == sha256_file(ckpt, chunk_bytes=4096) and expert["fit_run_id"] == run_id
        params = MlflowClient(uri).get_run(results["mlflow"]["run_id"]).data.params
        assert params["cascade.checkpoints_sha256"] == digest and params["cascade.fit_run_ids"] == run_id
        recorded.append(digest)
    assert recorded[0] != recorded[1]


def test_a_missing_file_listed_in_sha256sums_is_named_as_a_perturbation_file_regression(tmp_path):
    """The SHA256SUMS check hashed the file before it was read: a listed file that is not there was `[Errno 2] No
    such file or directory`, not the reader's "perturbation file not found"."""
    from regnet_pl.data.frame import DataError
    from regnet_pl.evaluation import _read_passes

    (tmp_path / "SHA256SUMS").write_bytes((REPO / "conf" / "perturbations" / "SHA256SUMS").read_bytes())
    missing = tmp_path / "synthetic_test_20deg_1.5m.csv"
    with pytest.raises(DataError, match=f"^{missing}: perturbation file not found$"):
        _read_passes(missing, 1)


def test_wrong_column_count_in_the_perturbation_csv(trained, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("id,roll_deg,pitch_deg,yaw_deg,x_m,y_m,z_m\n0,1,2,3,0.1,0.2\n")
    rc = main(["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)),
               "--perturbations", str(bad), "--no-mlflow", "--quiet"])
    assert rc == 2
    assert "bad.csv:2: expected 7 columns, got 6" in capsys.readouterr().err


@pytest.mark.parametrize("option", ["--out", "--plots-dir"])
def test_unwritable_outputs_are_refused_before_the_protocol_regression(trained, tmp_path, capsys, option):
    """A folder as --out (or a file as --plots-dir) failed with a traceback after the whole evaluation, leaving
    an empty <out>_plots/ folder behind."""
    folder, file = tmp_path / "results", tmp_path / "plots"
    folder.mkdir()
    file.write_text("")
    outs = (["--out", str(folder)] if option == "--out"
            else ["--out", str(tmp_path / "r.json"), "--plots-dir", str(file)])
    rc = main(["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)),
               "--perturbations", str(REPO / "conf/perturbations/synthetic_test_20deg_1.5m.csv"), "--passes", "1",
               "--no-mlflow", "--quiet", *outs])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("regnet evaluate: error: ") and err.count("\n") == 1
    assert (f"--out {folder}: exists and is a folder" if option == "--out"
            else f"--plots-dir {file}: exists and is not a folder") in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plots", "results"]


def test_outputs_never_replace_an_input_regression(trained, tmp_path, capsys):
    """--out on the perturbation CSV replaced it with the results, and plots in images/ broke the folder."""
    csv = tmp_path / "p.csv"
    csv.write_bytes((REPO / "conf/perturbations/synthetic_test_20deg_1.5m.csv").read_bytes())
    drive = trained["data"] / DRIVE.format(2)
    base = ["--cascade", str(trained["cascade"]), "--data", str(drive), "--perturbations", str(csv), "--passes", "1",
            "--no-mlflow", "--quiet"]
    for outs, message in (
        (["--out", str(csv)], f"--out {csv}: is the input file {csv}"),
        (["--out", str(trained["cascade"])], f"--out {trained['cascade']}: is the input file"),
        (["--out", str(trained["ckpt"])], f"--out {trained['ckpt']}: is the input file"),
        (["--out", str(drive.parent / "calib_cam_to_cam.txt")], "calib_cam_to_cam.txt: is the input file"),
        (["--plots-dir", str(drive / "image_02" / "data")], f"lies in the input folder {drive}"),
        (["--out", str(drive / "results.json")], f"--out {drive / 'results.json'}: lies in the input folder"),
    ):
        assert main([*base, *outs]) == 2
        assert message in capsys.readouterr().err
    assert csv.read_bytes() == (REPO / "conf/perturbations/synthetic_test_20deg_1.5m.csv").read_bytes()
    assert not list((drive / "image_02" / "data").glob("fig*")) and not (drive / "results.json").exists()


def test_an_unusable_tracking_uri_is_refused_before_the_protocol_regression(trained, tmp_path, capsys):
    """It was found after the whole evaluation, which left a plots folder without a JSON."""
    out = tmp_path / "r.json"
    (tmp_path / "a_file").write_text("")
    rc = main(["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)),
               "--perturbations", str(REPO / "conf/perturbations/synthetic_test_20deg_1.5m.csv"), "--passes", "1",
               "--quiet", "--out", str(out), "--tracking-uri", f"sqlite:///{tmp_path / 'a_file' / 'x.db'}"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--tracking-uri sqlite:///" in err and "cannot open the MLflow tracking store" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_a_deleted_experiment_or_missing_parent_run_is_refused_before_the_protocol_regression(trained, tmp_path,
                                                                                             capsys):
    """An empty or deleted --experiment and an unknown --parent-run-id were found when logging, after the whole
    evaluation (results lost without --out), or (the parent) never."""
    import mlflow

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    client.delete_experiment(client.create_experiment("gone"))
    base = ["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)),
            "--perturbations", str(REPO / "conf/perturbations/synthetic_test_20deg_1.5m.csv"), "--passes", "1",
            "--quiet", "--tracking-uri", uri]
    for extra, message in [(["--experiment", ""], "--experiment: give a name, got ''"),
                           (["--experiment", "gone"], "--experiment gone: deleted in sqlite:///"),
                           (["--parent-run-id", "0123abcd"], "--parent-run-id 0123abcd: no such run in sqlite:///")]:
        assert main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert message in err, err


def test_a_rerun_into_the_same_out_leaves_no_plots_of_the_earlier_drive_regression(trained, tmp_path):
    out = tmp_path / "r.json"
    base = ["--cascade", str(trained["cascade"]), "--perturbations",
            str(REPO / "conf/perturbations/synthetic_test_20deg_1.5m.csv"), "--passes", "1", "--no-mlflow", "--quiet",
            "--out", str(out)]
    keep = tmp_path / "r_plots" / "notes.txt"
    for drive in (1, 2):
        assert main([*base, "--data", str(trained["data"] / DRIVE.format(drive))]) == 0
        keep.write_text("a file of the user's")
    listed = {Path(p).name for p in json.loads(out.read_text())["plots"]}
    on_disk = {p.name for p in (tmp_path / "r_plots").iterdir()}
    assert on_disk == listed | {"notes.txt"}
    assert all("drive_0002" in n for n in listed if n.startswith("overlay_"))
    assert not list(tmp_path.glob(".regnet-eval-*"))


def test_missing_checkpoint_named_with_the_cascade_file(tmp_path, capsys):
    cascade = tmp_path / "c.yaml"
    cascade.write_text("experts: [runs/nothing/best.ckpt]\n")
    rc = main(["--cascade", str(cascade), "--data", str(tmp_path), "--perturbations", "x.csv", "--no-mlflow"])
    assert rc == 2
    err = capsys.readouterr().err
    assert ("c.yaml: expert checkpoint not found: runs/nothing/best.ckpt (relative paths are taken from the cascade "
            f"file's folder: not at {tmp_path / 'runs/nothing/best.ckpt'}") in err


def test_too_many_passes(trained, capsys):
    csv = REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv"
    rc = main(["--cascade", str(trained["cascade"]), "--data", str(trained["data"] / DRIVE.format(2)),
               "--perturbations", str(csv), "--passes", "101", "--no-mlflow", "--quiet"])
    assert rc == 2 and "--passes must be between 1 and the 100 rows" in capsys.readouterr().err


def test_falls_stage_by_stage_names_the_stage_that_did_not():
    def stage(i, angle, trans):
        return {"index": i, "name": f"s{i}", "single": {"angle_deg_mean": angle, "translation_m_mean": trans}}

    assert falls_stage_by_stage([stage(0, 10, 1), stage(1, 5, 0.5), stage(2, 1, 0.1)]) == []
    bad = falls_stage_by_stage([stage(0, 10, 1), stage(1, 5, 0.5), stage(2, 6, 0.1)])
    assert len(bad) == 1 and bad[0].startswith("stage 2 (s2): angle_deg_mean")


def test_success_rates_need_both_bounds():
    T = params_to_se3(torch.tensor([[0.0, 0.0, np.radians(0.5), 0.01, 0, 0],   # both within 1°/2.5 cm
                                    [0.0, 0.0, np.radians(0.5), 0.03, 0, 0],   # translation too large
                                    [0.0, 0.0, np.radians(1.5), 0.01, 0, 0]], dtype=torch.float64))
    stats = error_stats(T, torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    assert stats["success_1deg_2.5cm"] == pytest.approx(1 / 3)
    assert stats["success_2deg_5cm"] == pytest.approx(1.0)
    assert stats["yaw_deg_median"] == pytest.approx(0.5) and stats["x_m_mean"] == pytest.approx(0.05 / 3)


def test_the_papers_measure_is_the_mean_of_the_per_axis_errors():
    """The paper's 0.28° / 6 cm: the means of its yaw, pitch, roll errors 0.24°, 0.25°, 0.36° and of its x, y, z
    errors 7, 7, 4 cm — not the geodesic angle or the norm, which the table's first columns give."""
    params = torch.tensor([[np.radians(0.36), np.radians(0.25), np.radians(0.24), 0.07, 0.07, 0.04]],
                          dtype=torch.float64)
    stats = error_stats(params_to_se3(params), torch.eye(4, dtype=torch.float64)[None])
    assert stats["rotation_axis_mean_deg"] == pytest.approx(0.85 / 3, rel=1e-9)
    assert stats["translation_axis_mean_m"] == pytest.approx(0.06, rel=1e-9)
    assert stats["angle_deg_mean"] > 0.49 and stats["translation_m_mean"] == pytest.approx(0.1068, abs=1e-4)


def test_regression_a_constant_offset_shows_as_bias_not_only_as_error():
    """An x error of −14 cm on every pass (the f-halved BatchNorm cascade) read as 14 cm of error, the same as
    random ±14 cm would: the bias keys tell the two apart."""
    offset = params_to_se3(torch.tensor([[0.0, 0.0, 0.0, -0.14, 0.0, 0.0]], dtype=torch.float64))
    T_gt = params_to_se3(torch.tensor([[0.1, -0.2, 0.3, 1.0, 2.0, -0.5]], dtype=torch.float64)).expand(4, 4, 4)
    signs = torch.tensor([1.0, -1.0, 1.0, -1.0], dtype=torch.float64)
    spread = params_to_se3(torch.stack([torch.zeros(4), torch.zeros(4), torch.deg2rad(0.2 * signs).float(),
                                        torch.zeros(4), 0.05 * signs.float(), torch.zeros(4)], 1).double())
    constant = error_stats(T_gt @ offset, T_gt)
    assert constant["x_m_mean"] == pytest.approx(0.14) and constant["x_m_bias"] == pytest.approx(-0.14)
    random = error_stats(T_gt @ spread, T_gt)
    assert random["y_m_mean"] == pytest.approx(0.05) and random["y_m_bias"] == pytest.approx(0.0, abs=1e-12)
    assert random["yaw_deg_mean"] == pytest.approx(0.2) and random["yaw_deg_bias"] == pytest.approx(0.0, abs=1e-9)
    assert {k for k in constant if k.endswith("_bias")} == {f"{a}_bias" for a in
                                                           ("roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")}


# the files documented in conf/perturbations/README.md: (name, max rotation °, max translation m, seed)
SHIPPED = [("kitti_val_20deg_1.5m", 20, 1.5, 1001), ("kitti_test_20deg_1.5m", 20, 1.5, 1002),
           ("kitti_test_10deg_0.25m", 10, 0.25, 1003), ("kitti_test_2deg_0.2m", 2, 0.2, 1004),
           ("synthetic_test_20deg_1.5m", 20, 1.5, 2002), ("synthetic_test_10deg_0.25m", 10, 0.25, 2003),
           ("synthetic_test_2deg_0.2m", 2, 0.2, 2004)]


@pytest.mark.parametrize(("name", "rot", "trans", "seed"), SHIPPED)
def test_shipped_perturbations_are_their_seeds_draws(name, rot, trans, seed):
    phis = read_perturbations(REPO / "conf" / "perturbations" / f"{name}.csv")
    assert phis.shape == (100, 4, 4)
    torch.testing.assert_close(phis, fixed_decalibrations(100, rot, trans, seed), atol=1e-10, rtol=0)


def test_an_edited_shipped_perturbation_file_is_warned_of_regression(tmp_path):
    """Row 0 zeroed in place gave an initial error of 0 and the best run of the experiment, without a word."""
    from regnet_pl.data.files import sha256_file
    from regnet_pl.evaluation import _read_passes

    shipped = REPO / "conf" / "perturbations"
    listed = dict(reversed(line.split()) for line in (shipped / "SHA256SUMS").read_text().splitlines())
    assert listed == {p.name: sha256_file(p) for p in shipped.glob("*.csv")}  # every shipped file, as shipped
    copy = tmp_path / "synthetic_test_20deg_1.5m.csv"
    copy.write_bytes((shipped / copy.name).read_bytes())
    (tmp_path / "SHA256SUMS").write_bytes((shipped / "SHA256SUMS").read_bytes())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _read_passes(copy, 2)
    lines = copy.read_text().splitlines()
    lines[1] = "0,0,0,0,0,0,0"
    copy.write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match=r"synthetic_test_20deg_1.5m.csv: differs from the draws .*SHA256SUMS lists"):
        _read_passes(copy, 2)
    # regression: translations ×100 (a file in cm) warned for a cascade only, by its range, not for a baseline
    cm = tmp_path / "cm.csv"
    lines = (shipped / "synthetic_test_2deg_0.2m.csv").read_text().splitlines()
    cm.write_text("\n".join([lines[0], *(",".join([*r.split(",")[:4], *(str(100 * float(v)) for v in r.split(",")[4:])])
                                         for r in lines[1:])]) + "\n")
    with pytest.warns(UserWarning, match=r"cm.csv: its decalibrations reach ±19.7 m, farther than a camera sits from "
                                         r"its LiDAR \(5 m\): a file in cm"):
        _read_passes(cm, 2)


@pytest.mark.parametrize(("data", "message"), [
    ({"root": ".", "test": 5}, "data.test must be a list of folders, got 5"),
    ({"root": ".", "test": "2011_09_26/2011_09_26_drive_0001_sync"}, "data.test must be a list of folders"),
    ({"root": ["a"], "test": ["x"]}, r"data.root must be one folder, got \['a'\]"),
    ({"root": ".", "split": 3}, "data.split must be a split file, got 3"),
    # regression: it said "data.test (or data.split's test part) names no drives"
    ({"root": ".", "tset": ["x"]}, r"data takes no 'tset' \(did you mean test\?\)"),
])
def test_a_data_config_of_the_wrong_types_is_named_not_a_traceback_regression(tmp_path, data, message):
    # test: 5 gave "TypeError: 'int' object is not iterable", and a string was read one character at a time
    from regnet_pl.data.frame import DataError
    from regnet_pl.protocol import open_sequences

    config = tmp_path / "data.yaml"
    config.write_text(json.dumps({"data": data}))
    with pytest.raises(DataError, match=rf"{config}: {message}"):
        open_sequences([str(config)], None)


def test_the_protocol_api_takes_one_folder_or_source_and_names_bad_phis_regression(tiny_synthetic_root):
    """open_sequences("…/drive") read the path as its characters ("25 of the 26 --data folders are missing: w, o,
    r, k, …") and a Path was an AttributeError; run_protocol with one source was a TypeError, and float32 or P×6
    decalibrations were torch errors deep inside the cascade."""
    from regnet_pl.cascade import Cascade, Expert, Preprocessing
    from regnet_pl.models.regnet import RegNet
    from regnet_pl.protocol import open_sequences, run_protocol

    drive = tiny_synthetic_root / DRIVE.format(1)
    (source,) = open_sequences(str(drive), CROP)
    assert len(open_sequences(drive, CROP)) == 1 and len(open_sequences([drive], CROP)) == 1
    prep = Preprocessing(CROP, 0.2, 3, 1.0)
    cascade = Cascade([Expert.from_model(RegNet(input_size=prep.network_size(CROP), width=0.125).eval(), prep)])
    phis = fixed_decalibrations(2, 20, 1.5, seed=5)
    run = run_protocol(cascade, source, phis.float(), progress=False, fig5_items=0, overlay_frames=0)
    assert run.T.shape[:2] == (2, 3)
    with pytest.raises(ValueError, match=r"phis: expected P×4×4 decalibrations .*, got \(2, 6\)"):
        run_protocol(cascade, [source], torch.zeros(2, 6), progress=False)


@pytest.mark.parametrize("suffix", [".yaml", ".yml"])
def test_a_data_configs_test_drives_and_the_files_no_output_may_replace(tiny_synthetic_root, tmp_path, suffix):
    """Mutation testing: a .yml data config left out of the files no result may replace, its split file left out
    too, or data.split's test drives read over the config's own data.test, went without a failing test."""
    from regnet_pl.protocol import data_config_files, open_sequences

    split = tmp_path / "split.yaml"
    split.write_text('test: [{date: "2011_09_26", drives: ["0002"]}]\n')
    config = tmp_path / f"data{suffix}"
    config.write_text(f"data:\n  root: {tiny_synthetic_root}\n  test: [{DRIVE.format(1)}]\n  split: {split}\n")
    (source,) = open_sequences(str(config), CROP)  # data.test wins over the split's test part
    assert source.folder.resolve() == (tiny_synthetic_root / DRIVE.format(1)).resolve()
    assert data_config_files(str(config)) == [config, split]
    config.write_text(f"data:\n  root: {tiny_synthetic_root}\n  split: {split}\n")
    (source,) = open_sequences(config, CROP)  # without data.test, the split's
    assert source.folder.resolve() == (tiny_synthetic_root / DRIVE.format(2)).resolve()
    assert data_config_files([config]) == [config, split]
    config.write_text(f"data:\n  root: {tiny_synthetic_root}\n  test: [{DRIVE.format(1)}]\n")
    assert data_config_files(config) == [config]
    assert data_config_files([str(tiny_synthetic_root / DRIVE.format(1))]) == []


def test_evaluate_warns_of_a_ground_truth_T_cam_velo_in_centimetres_regression(kitti_sample_with_T):
    """The test drive's T_cam_velo is the ground truth every error is measured from: one in cm (the camera 28.6 m
    from the LiDAR), a problem for `regnet check`, was evaluated against without a word (exit 0)."""
    from regnet_pl.protocol import open_sequences

    drive = kitti_sample_with_T(lambda T: np.block([[T[:3, :3], 100 * T[:3, 3:]], [T[3:]]]))
    with pytest.warns(UserWarning, match=r"calib_velo_to_cam.txt: T_cam_velo puts the camera 2\d\.\d\d m from the "
                                         r"LiDAR, expected at most 5 m .*is its translation in cm or mm\?"):
        open_sequences(drive, (370, 1224))


def test_drives_sharing_a_calibration_file_are_warned_of_it_once(kitti_sample_with_T):
    """Mutation testing: without the set of files already warned of, every drive of a KITTI date repeated its
    date's warning, and no test saw it."""
    from regnet_pl.protocol import open_sequences

    drive = kitti_sample_with_T(lambda T: np.block([[T[:3, :3], 100 * T[:3, 3:]], [T[3:]]]))
    other = drive.with_name("2011_09_26_drive_other_sync")
    other.mkdir()  # another drive of that date, with the same frames
    for child in drive.iterdir():
        (other / child.name).symlink_to(child.resolve())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert len(open_sequences([drive, other], (370, 1224))) == 2
    assert [str(w.message).count("calib_velo_to_cam.txt: T_cam_velo puts the camera") for w in caught] == [1]


def test_evaluate_warns_of_a_ground_truth_T_cam_velo_given_camera_to_lidar_regression(kitti_sample_with_T):
    """`regnet check`, fit, calibrate and monitor warn of a T_cam_velo given camera → LiDAR; evaluate measured every
    error from it without a word."""
    from regnet_pl.protocol import open_sequences

    drive = kitti_sample_with_T(np.linalg.inv)
    with pytest.warns(UserWarning, match=r"calib_velo_to_cam.txt: T_cam_velo rolls the camera 90° about its optical "
                                         r"axis with the LiDAR upright .*: is T_cam_velo LiDAR → camera"):
        open_sequences(drive, (370, 1224))


def test_summarize_pairs_each_pass_and_frame_with_that_frames_truth_and_times_per_estimate():
    """Frames of different calibrations (drives of two KITTI dates in one evaluation): the error of pass p, frame f
    is against frame f's truth, in the single-shot and the filtered rows, and a stage's ms/frame is its seconds over
    all P·F estimates. With one truth for every frame, truths paired with the wrong (pass, frame) read the same."""
    from regnet_pl.protocol import ProtocolRun, summarize

    rng = np.random.default_rng(11)
    P, F, Q = 3, 4, 2
    H = np.stack([transform(rng.normal(0, [5, 5, 5, 0.5, 0.5, 0.5])) for _ in range(F)])
    E = np.stack([[transform(rng.normal(0, [1, 1, 1, 0.05, 0.05, 0.05])) for _ in range(F)] for _ in range(P)])
    E_init = np.stack([[transform(rng.normal(0, [5, 5, 5, 0.5, 0.5, 0.5]))] * F for _ in range(P)])
    gt_f = H[[0, 2]]  # one truth per sequence (frames 0-1, 2-3)
    E_f = np.stack([[transform(rng.normal(0, [0.5, 0.5, 0.5, 0.02, 0.02, 0.02])) for _ in range(Q)]
                    for _ in range(P)])
    T = torch.from_numpy(np.stack([H[None] @ E_init, H[None] @ E], axis=2))  # P×F×2×4×4
    run = ProtocolRun(T, torch.from_numpy(H), torch.tensor([0, 0, 1, 1]), np.array([0.024]),
                      torch.from_numpy(E_init[:, 0]), [("oracle", None, None)], {}, torch.empty(0, 4, 4),
                      torch.empty(0, 4, 4), [], 1.0)
    T_f = torch.from_numpy(np.stack([gt_f[None] @ E_f] * 2, axis=2))  # P×Q×2×4×4: both stages the same
    stages = summarize(run, (T_f, torch.from_numpy(gt_f)))
    assert [s["time_ms_per_frame"] for s in stages] == [0.0, pytest.approx(0.024e3 / (P * F), rel=1e-12)]
    for k, residuals in enumerate((E_init, E)):
        for mode, expected in (("single", _expected_stats(residuals.reshape(-1, 4, 4))),
                               ("filtered", _expected_stats(E_f.reshape(-1, 4, 4)))):
            for key, value in expected.items():
                assert stages[k][mode][key] == pytest.approx(value, rel=1e-9, abs=1e-12), (k, mode, key)


def test_an_error_that_stays_the_same_did_not_fall():
    def stage(i, angle, trans):
        return {"index": i, "name": f"s{i}", "single": {"angle_deg_mean": angle, "translation_m_mean": trans}}

    bad = falls_stage_by_stage([stage(0, 10, 1), stage(1, 5, 0.5), stage(2, 5, 0.1)])
    assert len(bad) == 1 and bad[0].startswith("stage 2 (s2): angle_deg_mean")


def test_the_success_bounds_are_strict(monkeypatch):
    """"<1°&2.5cm", "<2°&5cm": an error of exactly 2.5 cm or 5 cm, or of exactly 1° or 2°, is not a success."""
    import regnet_pl.protocol as protocol

    T = params_to_se3(torch.tensor([[0.0, 0, 0, 0.025, 0, 0], [0.0, 0, 0, 0.05, 0, 0]], dtype=torch.float64))
    stats = error_stats(T, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))
    assert stats["translation_m_median"] == pytest.approx(0.0375)  # the errors are 2.5 and 5 cm
    assert stats["success_1deg_2.5cm"] == 0.0 and stats["success_2deg_5cm"] == 0.5
    real = protocol.pose_error

    def exact_angles(T_est, T_gt):  # geodesic angles of exactly 1° and 2°, translations 0
        return real(T_est, T_gt) | {"angle_deg": torch.tensor([1.0, 2.0], dtype=torch.float64),
                                    "translation_m": torch.zeros(2, dtype=torch.float64)}

    monkeypatch.setattr(protocol, "pose_error", exact_angles)
    stats = error_stats(T, torch.eye(4, dtype=torch.float64).expand(2, 4, 4))
    assert stats["success_1deg_2.5cm"] == 0.0 and stats["success_2deg_5cm"] == 0.5


def _stats(angle, trans, rpy, xyz, success, axis_means, bias) -> dict[str, float]:
    mean_angle, median_angle = angle
    mean_trans, median_trans = trans
    out = {"angle_deg_mean": mean_angle, "angle_deg_median": median_angle, "translation_m_mean": mean_trans,
           "translation_m_median": median_trans, "success_1deg_2.5cm": success[0], "success_2deg_5cm": success[1],
           "rotation_axis_mean_deg": axis_means[0], "translation_axis_mean_m": axis_means[1], "count": 8}
    out |= {f"{a}_deg_mean": v for a, v in zip(("roll", "pitch", "yaw"), rpy, strict=True)}
    out |= {f"{a}_m_mean": v for a, v in zip("xyz", xyz, strict=True)}
    return out | {f"{a}_bias": v for a, v in zip(COMPONENTS[:6], bias, strict=True)}


def test_print_tables_puts_each_number_in_its_column_in_its_unit():
    """The printed tables: every cell of a stage's row from its own key (° as is, metres as cm, rates as %), roll/
    pitch/yaw and x/y/z in that order, and the bias and the paper's-measure lines from the filtered row."""
    from rich.console import Console

    from regnet_pl.report import print_tables

    single = _stats((1.234, 0.987), (0.0456, 0.0321), (0.11, 0.22, 0.33), (0.012, 0.034, 0.056), (0.25, 0.75),
                    (0.555, 0.0777), (0.1, 0.2, 0.3, 0.01, 0.02, 0.03))
    filtered = _stats((0.432, 0.345), (0.0234, 0.0123), (0.44, 0.55, 0.66), (0.078, 0.091, 0.023), (0.125, 0.625),
                      (0.283, 0.06), (-0.4, 0.5, -0.6, 0.04, -0.05, 0.06))
    initial = {"index": 0, "name": "initial", "time_ms_per_frame": 0.0, "single": single, "filtered": filtered}
    stage = {"index": 1, "name": "expert1", "time_ms_per_frame": 2.5, "single": single, "filtered": filtered}
    results = {"filter": "median", "perturbations": {"passes": 2}, "time": {"baseline_joint_ms_per_frame": None},
               "cascade": {"name": "tiny"}, "refine": None, "stages": [initial, stage]}
    console = Console(record=True, force_terminal=True, width=200)
    print_tables(results, console)
    text = console.export_text()
    single_part, filtered_part = text.split("temporally filtered (median over each sequence)")

    def row(part: str) -> list[str]:
        (line,) = [line for line in part.splitlines() if " expert1 " in line]
        return [cell.strip() for cell in line.split("│")[1:-1]]

    assert row(single_part) == ["1", "expert1", "1.234", "0.987", "4.56", "3.21", "0.11/0.22/0.33", "1.2/3.4/5.6",
                                "25.0%", "75.0%", "2.50"]
    assert row(filtered_part) == ["1", "expert1", "0.432", "0.345", "2.34", "1.23", "0.44/0.55/0.66", "7.8/9.1/2.3",
                                  "12.5%", "62.5%", "2.50"]
    assert "bias (mean signed error) roll/pitch/yaw -0.400/+0.500/-0.600°, x/y/z +4.0/-5.0/+6.0 cm" in filtered_part
    assert "the paper's measure (mean of the per-axis errors) 0.283° / 6.00 cm" in filtered_part
    # a baseline's filtered row is its joint estimate, which has its own cost; its single-shot row keeps the stage's
    results |= {"filter": "joint", "baseline": {"window": 10}, "time": {"baseline_joint_ms_per_frame": 7.5}}
    console = Console(record=True, force_terminal=True, width=200)
    print_tables(results, console)
    single_part, filtered_part = console.export_text().split("joint estimate over windows of <= 10 frames")
    assert row(single_part)[-1] == "2.50" and row(filtered_part)[-1] == "7.50"
