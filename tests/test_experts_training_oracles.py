"""`regnet experts` / `regnet fit` oracles that mutation testing showed missing: each expert's range and f reach both
the model and the data (which draws and encodes the decalibrations), the command line's and an expert's own overrides
come after the configs, a resume refuses a changed config or start, the best checkpoint is the one recorded, and
`regnet experts`' options reach the training."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
EXPERTS = ["e1_20deg_1.5m", "e2_10deg_1.0m", "e3_5deg_0.5m", "e4_2deg_0.2m", "e5_1deg_0.1m"]
RANGES = {"e1_20deg_1.5m": (20.0, 1.5), "e2_10deg_1.0m": (10.0, 1.0), "e3_5deg_0.5m": (5.0, 0.5),
          "e4_2deg_0.2m": (2.0, 0.2), "e5_1deg_0.1m": (1.0, 0.1)}
LINKED = ("representation", "f", "max_rotation_deg", "max_translation_m")


@pytest.fixture
def built_not_trained(monkeypatch, tiny_synthetic_root):
    """`regnet experts` whose fits are built by LightningCLI (configs, overrides, links) but not run: → expert name →
    (model hparams, data hparams, trainer, the argv it was given). Each fit 'writes' a best.ckpt holding its model's
    hyperparameters, as a trained one would."""
    from regnet_pl import training

    built: dict[str, tuple[dict, dict, object, list[str]]] = {}
    real = training.run_lightning_cli

    def run_lightning_cli(argv, **kwargs):
        cli = real(argv[1:], run=False)  # run=False takes no subcommand
        ckpt_dir = Path(next(a for a in argv if a.startswith("--checkpoint.dirpath=")).split("=", 1)[1])
        built[ckpt_dir.parent.name] = (dict(cli.model.hparams), dict(cli.datamodule.hparams), cli.trainer, list(argv))
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        best = ckpt_dir / "best.ckpt"
        torch.save({"hyper_parameters": dict(cli.model.hparams)}, best)
        (ckpt_dir / "last.ckpt").write_bytes(best.read_bytes())
        return SimpleNamespace(trainer=SimpleNamespace(checkpoint_callback=SimpleNamespace(best_model_path=str(best))))

    monkeypatch.setattr(training, "run_lightning_cli", run_lightning_cli)
    return built


def test_every_expert_is_built_with_its_own_range_in_the_model_and_the_data(built_not_trained, tiny_synthetic_root,
                                                                           tmp_path):
    """conf/smoke.yaml sets ±20°/±1.5 m: each expert's config comes after it, and the range (with representation and f)
    reaches the data module too, whose decalibrations are drawn and encoded with it; `-- --model.f=40` and an
    expert's own override come after both."""
    from regnet_pl.experts import train_experts

    trained = train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out",
                            overrides=[f"--data.root={tiny_synthetic_root}", "--model.f=40", "--model.lr=0.01",
                                       "--model.representation=quaternion"],
                            per_expert_overrides={"e3_5deg_0.5m": ["--model.max_translation_m=0.4"]},
                            tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}", experiment="ranges",
                            cascade_dir=tmp_path / "cascades")
    assert list(built_not_trained) == EXPERTS  # in stage order
    for name, (model, data, trainer, _) in built_not_trained.items():
        rotation, translation = RANGES[name]
        if name == "e3_5deg_0.5m":
            translation = 0.4
        assert (model["max_rotation_deg"], model["max_translation_m"]) == (rotation, translation), name
        assert (model["f"], model["representation"], model["lr"]) == (40.0, "quaternion", 0.01), name
        assert {k: data[k] for k in LINKED} == {k: model[k] for k in LINKED}, name
        assert Path(trainer.checkpoint_callback.dirpath) == tmp_path / "out" / name / "checkpoints"
        assert trained[name] == tmp_path / "out" / name / "checkpoints" / "best.ckpt"
    assert not (tmp_path / "out" / "offline.yaml").exists()  # in --cascade-dir
    offline = yaml.safe_load((tmp_path / "cascades" / "offline.yaml").read_text())
    online = yaml.safe_load((tmp_path / "cascades" / "online.yaml").read_text())

    def named(files: list[str]) -> list[Path]:
        return [(tmp_path / "cascades" / f).resolve() for f in files]

    assert named(offline["experts"]) == [trained[n].resolve() for n in EXPERTS]
    assert named(online["experts"]) == [trained[n].resolve() for n in EXPERTS[3:]]  # e4, e5 (paper Sec. IV-C)
    assert offline["representation"] == online["representation"] == "quaternion"
    records = {n: json.loads((tmp_path / "out" / n / "fit.json").read_text()) for n in EXPERTS}
    assert all(r["finished"] and r["best"] == str(trained[n]) for n, r in records.items())


def test_a_fit_links_the_models_range_f_and_representation_into_the_data(tiny_synthetic_root, tmp_path):
    """`regnet fit` takes representation, f and the range once, on the model; the data draw and encode with them."""
    from regnet_pl.training import run_lightning_cli

    cli = run_lightning_cli(["--config", str(REPO / "conf" / "smoke.yaml"), f"--data.root={tiny_synthetic_root}",
                             f"--checkpoint.dirpath={tmp_path / 'ckpt'}", "--trainer.logger=false",
                             "--model.representation=euler", "--model.f=40", "--model.max_rotation_deg=5",
                             "--model.max_translation_m=0.3"], run=False)
    expected = {"representation": "euler", "f": 40.0, "max_rotation_deg": 5.0, "max_translation_m": 0.3}
    assert {k: cli.model.hparams[k] for k in LINKED} == expected
    assert {k: cli.datamodule.hparams[k] for k in LINKED} == expected


@pytest.mark.parametrize("changed", ["data config", "expert config", "start"])
def test_a_resume_refuses_an_expert_whose_config_or_start_changed(built_not_trained, tiny_synthetic_root, tmp_path,
                                                                  changed):
    """A finished expert is skipped by --resume only if its configs' contents and its start are those it was trained
    with: an edited range in conf/experts/e2*.yaml, or a warm start dropped, is another expert."""
    from regnet_pl.experts import train_experts

    config = tmp_path / "smoke.yaml"
    shutil.copy(REPO / "conf" / "smoke.yaml", config)
    expert_dir = tmp_path / "experts"
    shutil.copytree(REPO / "conf" / "experts", expert_dir)

    def train(resume: bool, warm_start: bool = True) -> dict:
        return train_experts([config], tmp_path / "out", only="e1,e2", overrides=[f"--data.root={tiny_synthetic_root}"],
                             expert_dir=expert_dir, tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}",
                             warm_start=warm_start, resume=resume)

    train(resume=False)
    built_not_trained.clear()
    train(resume=True)
    assert built_not_trained == {}  # the same settings: nothing trained again
    if changed == "data config":
        config.write_text(config.read_text().replace("lr: 1.0e-4", "lr: 1.0e-3"))
        expected = rf"expert e1_20deg_1.5m .* other settings \(config {config} changed\)"
    elif changed == "expert config":
        e2 = expert_dir / "e2_10deg_1.0m.yaml"
        e2.write_text(e2.read_text().replace("max_rotation_deg: 10", "max_rotation_deg: 8"))
        expected = rf"expert e2_10deg_1.0m .* other settings \(config {e2} changed\)"
    else:
        expected = r"expert e2_10deg_1.0m .* other settings \(it was trained with --trainer.callbacks\+=.*InitFrom"
    with pytest.raises(ValueError, match=expected):
        train(resume=True, warm_start=changed != "start")
    assert built_not_trained == {}


def test_regnet_experts_passes_its_options_on(monkeypatch, tmp_path):
    """--warm-start, --fine-tune-from, --resume, --cascade-dir, --expert-dir and --preset each reach the training."""
    from regnet_pl import experts

    seen = []
    monkeypatch.setattr(experts, "train_experts", lambda *a, **k: seen.append((a, k)) or {})
    data, preset = REPO / "conf" / "synthetic.yaml", REPO / "conf" / "smoke.yaml"
    assert experts.main(["--data-config", str(data), "--preset", str(preset), "--preset", "none",
                         "--out-dir", str(tmp_path / "o"), "--cascade-dir", str(tmp_path / "c"),
                         "--expert-dir", str(tmp_path / "x"), "--warm-start", "--resume", "--only", "e2"]) == 0
    (args, kwargs), = seen
    assert args == ([data, preset], tmp_path / "o", "e2", [], tmp_path / "c", experts.DEFAULT_TRACKING_URI,
                    experts.DEFAULT_EXPERIMENT, tmp_path / "x")
    assert kwargs == {"warm_start": True, "fine_tune_from": None, "resume": True}
    seen.clear()
    assert experts.main(["--data-config", str(data), "--fine-tune-from", str(tmp_path / "f")]) == 0
    assert seen[0][0][0] == [data, Path("conf/cpu_small.yaml")]  # the default preset, after the data config
    assert seen[0][1] == {"warm_start": False, "fine_tune_from": tmp_path / "f", "resume": False}


def test_a_fits_checkpoints_keep_the_lowest_validation_loss_and_the_last_step(tiny_synthetic_root, tmp_path):
    """Mutation testing: ``checkpoint.mode`` max (best.ckpt the worst validation: the cascade files name it), another
    monitored metric, no last.ckpt or a seed other than 0 by default went without a failing test."""
    from regnet_pl.training import run_lightning_cli

    cli = run_lightning_cli(["--config", str(REPO / "conf" / "smoke.yaml"), f"--data.root={tiny_synthetic_root}",
                             f"--checkpoint.dirpath={tmp_path / 'ckpt'}", "--trainer.logger=false"], run=False)
    ckpt = cli.trainer.checkpoint_callback
    assert (ckpt.monitor, ckpt.mode, ckpt.filename, ckpt.save_last) == ("val/loss", "min", "best", True)
    assert cli.parser.get_defaults()["seed_everything"] == 0  # conf/smoke.yaml sets its own


def test_predictions_csv_holds_each_frames_phi_estimate_error_and_t_hat_against_float64(tmp_path, capsys):
    """Mutation testing: φ in radians, φ̂ written for φ or T_gt for T̂ went without a failing test: only the header
    and row count were checked. (The error of the truth against the estimate is the same: an inverse keeps the
    angle and the translation norm.)"""
    import csv

    import numpy as np
    from oracles import pose_params, transform

    from regnet_pl.training import WritePredictions

    rng = np.random.default_rng(2)
    n = 3
    phi, phi_hat = ([transform(rng.normal(0, [5, 5, 5, 0.3, 0.3, 0.3])) for _ in range(n)] for _ in range(2))
    T_gt = [transform(rng.normal(0, [30, 30, 30, 1, 1, 1])) for _ in range(n)]
    T_hat = [g @ transform(rng.normal(0, [2, 2, 2, 0.2, 0.2, 0.2])) for g in T_gt]
    batch = {k: torch.from_numpy(np.stack(v)) for k, v in
             {"phi": phi, "phi_hat": phi_hat, "T_hat": T_hat, "T_gt": T_gt}.items()}
    batch["frame_id"] = [f"drive/{i:010d}" for i in range(n)]
    writer = WritePredictions(tmp_path / "predictions.csv")
    writer.write_on_epoch_end(SimpleNamespace(world_size=1, loggers=[]), None, [[batch]], [])
    rows = list(csv.DictReader((tmp_path / "predictions.csv").open()))
    axes = ("roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")
    for i, row in enumerate(rows):
        assert row["frame_id"] == batch["frame_id"][i]
        for name, T in (("phi", phi[i]), ("phi_hat", phi_hat[i])):
            np.testing.assert_allclose([float(row[f"{name}_{a}"]) for a in axes], pose_params(T), rtol=1e-7, atol=1e-9)
        E = np.linalg.inv(T_gt[i]) @ T_hat[i]  # the estimate's residual, in the truth's camera frame
        angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
        assert float(row["angle_deg"]) == pytest.approx(angle, rel=1e-7)
        assert float(row["translation_m"]) == pytest.approx(np.linalg.norm(E[:3, 3]), rel=1e-7)
        np.testing.assert_allclose([float(row[f"T_hat_{r}{c}"]) for r in range(3) for c in range(4)],
                                   T_hat[i][:3].ravel(), rtol=1e-7, atol=1e-9)
    assert len(rows) == n and "wrote" in capsys.readouterr().out
