"""`regnet demo` settings, and (slow) the whole demo on a tiny synthetic set in a scratch folder."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
import torch
import yaml

from regnet_pl.data.synthetic.rig import file_rig
from regnet_pl.demo import load_settings, main, synthetic_sets

REPO = Path(__file__).resolve().parents[1]
BASE = "synthetic: {}\nfit_configs: []\nexperts: {}\nout_dir: x\n"
SETS = "synthetic: {{out: d, sets: {}}}\nfit_configs: []\nexperts: {{}}\nout_dir: x\nevaluate: {{}}\n"


def valid(**changes: str) -> str:
    """Settings that load (run from the repository root), with top-level entries replaced by ``changes``."""
    entries = {"synthetic": "{out: data/synthetic}", "fit_configs": "[conf/demo_fit.yaml]", "experts": "{e1: {}}",
               "out_dir": "x",
               "evaluate": "{data: [a], perturbations: conf/perturbations/synthetic_test_20deg_1.5m.csv}",
               **changes}
    return "".join(f"{k}: {v}\n" for k, v in entries.items())


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


EXPERTS = ["e1_20deg_1.5m", "e2_10deg_1.0m", "e3_5deg_0.5m", "e4_2deg_0.2m", "e5_1deg_0.1m"]


@pytest.mark.parametrize("name", ["demo.yaml", "bench_accuracy.yaml", "bench_accuracy_paper.yaml",
                                  "bench_accuracy_fscaled.yaml", "demo_bn.yaml", "bench_accuracy_photometric.yaml",
                                  "bench_finetune.yaml", "bench_finetune_photometric.yaml",
                                  "bench_finetune_lidar.yaml", "bench_finetune_traffic.yaml",
                                  "bench_finetune_kitti_lidar.yaml", "demo_example_720p.yaml"])
def test_shipped_demo_settings_load(name, monkeypatch):
    monkeypatch.chdir(REPO)  # their paths are relative to the repository root
    settings = load_settings(REPO / "conf" / name)
    assert list(settings["experts"]) == ["e1", "e2", "e3", "e4", "e5"]
    assert all(isinstance(s.get("date", ""), str) for s in synthetic_sets(settings["synthetic"]))
    for s in synthetic_sets(settings["synthetic"]):
        if str(s.get("rig", "kitti")).endswith(".yaml"):
            file_rig(REPO / s["rig"])  # an own rig's calib.yaml that regnet synth takes
    for config in settings["fit_configs"]:
        assert (REPO / config).is_file(), config
    assert (REPO / settings["evaluate"]["perturbations"]).is_file()


def test_null_overrides_and_a_null_filter_load(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    text = valid(experts="{e1: {}, e3: null}",
                 evaluate="{data: [a], perturbations: conf/perturbations/synthetic_test_20deg_1.5m.csv, filter: null}")
    assert load_settings(_write(tmp_path / "demo.yaml", text))["experts"]["e3"] is None


def test_extends_merges_the_base_file_key_by_key(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    base = load_settings(REPO / "conf" / "bench_accuracy_paper.yaml")
    variant = load_settings(REPO / "conf" / "bench_accuracy_fscaled.yaml")
    assert variant["experts"]["e3"] == {**base["experts"]["e3"], "model.f": 40.0}  # overrides add up
    assert variant["out_dir"] == "runs/bench_fscaled"
    assert {k: v for k, v in variant.items() if k not in ("experts", "out_dir")} == \
        {k: v for k, v in base.items() if k not in ("experts", "out_dir")}
    # a mapping the base file lacks is taken as it is
    _write(tmp_path / "base.yaml", "".join(line for line in valid().splitlines(True) if not line.startswith("synth")))
    added = _write(tmp_path / "added.yaml", f"extends: {tmp_path / 'base.yaml'}\nsynthetic: {{out: data/synthetic}}\n")
    assert load_settings(added)["synthetic"] == {"out": "data/synthetic"}
    loop = _write(tmp_path / "loop.yaml", f"extends: {tmp_path / 'loop.yaml'}\n")
    with pytest.raises(ValueError, match="loop.yaml: extends itself"):
        load_settings(loop)
    with pytest.raises(ValueError, match="nope.yaml: demo settings not found \\(extended by .*v.yaml\\)"):
        load_settings(_write(tmp_path / "v.yaml", "extends: nope.yaml\n"))
    with pytest.raises(ValueError, match="v.yaml: extends must be one settings file"):
        load_settings(_write(tmp_path / "v.yaml", "extends: [a.yaml, b.yaml]\n"))


def test_synthetic_sets_share_out_and_workers():
    flat = {"out": "d", "drives": 4, "frames": 40, "seed": 0, "workers": 2}
    assert synthetic_sets(flat) == [{"drives": 4, "frames": 40, "seed": 0, "workers": 2}]
    sets = {"out": "d", "workers": 2, "sets": [{"drives": 2, "frames": 40, "seed": 7},
                                                {"drives": 9, "frames": 4, "seed": 8, "date": "2011_09_28"}]}
    assert synthetic_sets(sets) == [{"workers": 2, "drives": 2, "frames": 40, "seed": 7},
                                    {"workers": 2, "drives": 9, "frames": 4, "seed": 8, "date": "2011_09_28"}]
    # a set's own value wins over the section's
    assert synthetic_sets({"out": "d", "frames": 5, "sets": [{"frames": 40}, {"date": "2011_09_28"}]}) == \
        [{"frames": 40}, {"frames": 5, "date": "2011_09_28"}]


@pytest.mark.parametrize(("text", "message"), [
    ("synthetic: {}\n", "missing key\\(s\\) fit_configs, experts, out_dir, evaluate"),
    ("", "missing key\\(s\\) synthetic, fit_configs, experts, out_dir, evaluate"),  # an empty file
    (BASE + "evaluate: {passes: 2}\nextra: 1\n", "unknown key\\(s\\) extra"),
    (BASE + "evaluate: {passes: 2, filtr: mean}\n", "unknown key\\(s\\) evaluate.filtr"),
    ("[1, 2\n", "not valid YAML"),
    ("synthetic: {drives: 2}\nfit_configs: []\nexperts: {}\nout_dir: x\nevaluate: {}\n", "synthetic must be"),
    (SETS.format("[{drives: 2, seed: 0}, {drives: 9, seed: 1}]"), "synthetic.sets: each set needs its own date"),
    (SETS.format('[{drives: 2}, {drives: 9, date: "2011_09_26"}]'), "synthetic.sets: each set needs its own date"),
    (SETS.format("[{drives: 2, seeds: 0}]"), "synthetic.sets: unknown key\\(s\\) seeds"),
    (SETS.format("[]"), "synthetic.sets must be a non-empty list"),
    ("synthetic: {out: d, drive: 2}\nfit_configs: []\nexperts: {}\nout_dir: x\nevaluate: {}\n",
     "synthetic: unknown key\\(s\\) drive"),
    (SETS.format("[{drives: 2, date: 2011_09_28}]"), "synthetic.sets: date 20110928 is a number"),
    # regressions: each was found only after the data generation and the five trainings, or not at all
    (valid(fit_configs="conf/synthetic.yaml"), "fit_configs must be a non-empty list of config files, got 'conf"),
    (valid(fit_configs="[conf/nope.yaml]"), "fit_configs: conf/nope.yaml not found"),
    (valid(warm_start='"false"'), "warm_start must be true or false \\(unquoted\\), got 'false'"),
    (valid(fine_tune_from="[runs/x]"), "fine_tune_from must be a folder of experts"),
    (valid(torch_threads="two"), "torch_threads must be an integer >= 1 or null, got 'two'"),
    (valid(torch_threads="true"), "torch_threads must be an integer >= 1 or null, got True"),  # not 1
    (valid(torch_threads="0"), "torch_threads must be an integer >= 1 or null, got 0"),
    (valid(out_dir="[a]"), "out_dir must be a folder, got \\['a'\\]"),
    (valid(evaluate="{data: [1], perturbations: x.csv}"), "evaluate.data must be a non-empty list of drives"),
    (valid(evaluate="{data: [a], perturbations: 3}"), "evaluate.perturbations must be a perturbation CSV file, got 3"),
    (valid(evaluate="{data: [a], perturbations: nope.csv}"), "evaluate.perturbations: nope.csv not found"),
    (valid(evaluate="{data: a, perturbations: x.csv}"), "evaluate.data must be a non-empty list of drives"),
    (valid(evaluate="{data: [a], perturbations: x.csv, filter: medain}"), "evaluate.filter must be one of median"),
    (valid(evaluate="{data: [a], perturbations: x.csv, passes: 0}"), "evaluate.passes must be an integer >= 1"),
    (valid(evaluate="{data: [a], perturbations: x.csv, batch_size: 0}"), "evaluate.batch_size must be an integer"),
    (valid(experts="{e1: {}, e2: 3}"), "experts must map expert names"),
])
def test_bad_settings_name_the_file_and_key(tmp_path, text, message, monkeypatch):
    monkeypatch.chdir(REPO)
    assert load_settings(_write(tmp_path / "ok.yaml", valid()))  # the base of the cases above loads
    path = tmp_path / "demo.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=f"demo.yaml: {message}"):
        load_settings(path)


@pytest.mark.slow
def test_demo_end_to_end_on_a_tiny_set(tmp_path, monkeypatch):
    from mlflow import MlflowClient

    monkeypatch.chdir(tmp_path)
    (tmp_path / "conf").symlink_to(REPO / "conf")
    fit = {
        "seed_everything": 0,
        "model": {"width": 0.125, "lr": 1e-4},
        "data": {"root": "data", "train": ["2011_09_26/2011_09_26_drive_0001_sync"],
                 "val": ["2011_09_26/2011_09_26_drive_0002_sync"], "crop": [370, 1224], "scale": 0.2,
                 "densify_kernel": 3, "batch_size": 2, "normalization_samples": 2},
        "trainer": {"max_epochs": -1, "max_steps": 2, "limit_val_batches": 1, "num_sanity_val_steps": 0,
                    "enable_model_summary": False},
    }
    (tmp_path / "fit.yaml").write_text(yaml.safe_dump(fit))
    settings = {
        "synthetic": {"out": "data", "drives": 2, "frames": 3, "seed": 0},
        "fit_configs": ["fit.yaml"],
        "experts": {f"e{i}": {"trainer.max_steps": 2} for i in range(1, 6)},
        "warm_start": True,
        "out_dir": "runs/demo",
        "evaluate": {"data": ["2011_09_26/2011_09_26_drive_0002_sync"],
                     "perturbations": "conf/perturbations/synthetic_test_20deg_1.5m.csv", "passes": 2,
                     "filter": "median", "batch_size": 3},
        "tracking_uri": f"sqlite:///{tmp_path / 'mlflow.db'}",
        "experiment": "demo-test",
    }
    (tmp_path / "demo.yaml").write_text(yaml.safe_dump(settings))
    assert main(["--config", "demo.yaml"]) == 0  # not --strict: a 2-step cascade need not improve
    results = json.loads((tmp_path / "runs" / "demo" / "results.json").read_text())
    assert len(results["stages"]) == 6
    cascade = yaml.safe_load((tmp_path / "runs" / "demo" / "offline.yaml").read_text())
    assert cascade["experts"] == [f"experts/{n}/checkpoints/best.ckpt" for n in EXPERTS]  # beside the file
    online = yaml.safe_load((tmp_path / "runs" / "demo" / "online.yaml").read_text())
    assert online["experts"] == cascade["experts"][3:]
    client = MlflowClient(settings["tracking_uri"])
    exp = client.get_experiment_by_name("demo-test")
    runs = client.search_runs([exp.experiment_id])
    parent = next(r for r in runs if r.info.run_name == "demo")
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert sorted(r.info.run_name for r in children) == sorted([*EXPERTS, "evaluate offline"])
    assert parent.info.status == "FINISHED" and "demo/total_s" in parent.data.metrics
    e2 = next(r for r in children if r.info.run_name == "e2_10deg_1.0m")
    assert e2.data.tags["regnet.init_from"].endswith("e1_20deg_1.5m/checkpoints/best.ckpt")


def test_select_experts_by_short_or_full_name():
    from regnet_pl.experts import expert_configs, select_experts

    configs = expert_configs(REPO / "conf" / "experts")
    assert list(configs) == EXPERTS
    assert list(select_experts(configs, "e4,e1")) == ["e1_20deg_1.5m", "e4_2deg_0.2m"]  # stage order kept
    assert list(select_experts(configs, "e5_1deg_0.1m")) == ["e5_1deg_0.1m"]
    with pytest.raises(ValueError, match="--only: no expert 'e9'"):
        select_experts(configs, "e9")


def test_a_fit_of_an_expert_config_by_hand_never_writes_where_the_cascade_files_look_regression():
    """conf/experts/e*.yaml set `regnet experts`' own checkpoint folders, so a `regnet fit` of one by hand replaced
    last.ckpt of the expert that conf/cascade/*.yaml name, and wrote best-v1.ckpt beside its best.ckpt."""
    from regnet_pl.experts import expert_configs

    cascade = {str((REPO / "conf" / "cascade" / e).resolve().parent)
               for e in yaml.safe_load((REPO / "conf" / "cascade" / "offline.yaml").read_text())["experts"]}
    assert len(cascade) == 5
    for name, path in expert_configs(REPO / "conf" / "experts").items():
        dirpath = yaml.safe_load(path.read_text())["checkpoint"]["dirpath"]
        assert dirpath == f"runs/fit/{name}/checkpoints" and str((REPO / dirpath).resolve()) not in cascade


def test_cascade_files_name_checkpoints_from_their_own_folder(tmp_path, monkeypatch):
    from regnet_pl.experts import write_cascade_file

    project, outside = tmp_path / "project", tmp_path / "outside"
    ckpt = project / "runs" / "e1" / "best.ckpt"
    (tmp_path / "elsewhere" / "conf").mkdir(parents=True)
    project.mkdir()
    (project / "linked").symlink_to(tmp_path / "elsewhere" / "conf")  # a '..' from it leaves the project
    bundle = outside / "bundle"
    monkeypatch.chdir(project)
    cases = [(project / "runs" / "offline.yaml", [ckpt], "e1/best.ckpt"),         # a bundle: below the file
             (project / "conf" / "offline.yaml", [ckpt], "../runs/e1/best.ckpt"),  # one project tree
             (project / "linked" / "offline.yaml", [ckpt], None),                  # through the symlink
             (bundle / "offline.yaml", [bundle / "e1.ckpt"], "e1.ckpt"),           # a bundle elsewhere
             (outside / "offline.yaml", [ckpt], str(ckpt.resolve()))]              # elsewhere: absolute
    for path, checkpoints, expected in cases:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_cascade_file(path, "offline", checkpoints, "dual_quaternion", "a comment")
        (written,) = yaml.safe_load(path.read_text())["experts"]
        assert expected is None or written == expected
        assert (path.parent / written).resolve() == checkpoints[0].resolve()


def test_fine_tuning_starts_every_expert_from_its_own_checkpoint(tmp_path, monkeypatch):
    from regnet_pl import experts

    earlier = tmp_path / "earlier"
    starts: dict[str, object] = {}

    def fake_train(name, cfg, configs, out_dir, extra, uri, experiment, parent, init, **kwargs):
        starts[name] = init
        return out_dir / name / "checkpoints" / "best.ckpt"

    monkeypatch.setattr(experts, "train_expert", fake_train)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    config = REPO / "conf" / "smoke.yaml"
    with pytest.raises(FileNotFoundError, match="missing: .*e1_20deg_1.5m/checkpoints/best.ckpt"):
        experts.train_experts([config], tmp_path / "new", only="e1,e3", tracking_uri=uri, fine_tune_from=earlier)
    assert starts == {}  # refused before any training
    for name in ("e1_20deg_1.5m", "e3_5deg_0.5m"):
        (earlier / name / "checkpoints").mkdir(parents=True)
        (earlier / name / "checkpoints" / "best.ckpt").write_bytes(b"")
    with pytest.raises(ValueError, match="give one of them"):
        experts.train_experts([config], tmp_path / "new", only="e1,e3", tracking_uri=uri, fine_tune_from=earlier,
                              warm_start=True)
    experts.train_experts([config], tmp_path / "new", only="e1,e3", tracking_uri=uri, fine_tune_from=earlier)
    assert starts == {n: earlier / n / "checkpoints" / "best.ckpt" for n in ("e1_20deg_1.5m", "e3_5deg_0.5m")}


@pytest.mark.parametrize("rank", [0, 1])
def test_under_ddp_only_rank_0_keeps_the_parent_run_and_the_cascade_files_regression(tmp_path, monkeypatch, rank):
    """Lightning runs `regnet experts` again in every other rank's process: each created an orphan MLflow parent
    run and wrote the cascade files again."""
    from mlflow import MlflowClient

    from regnet_pl import experts

    parents = []

    def fake_train(name, cfg, configs, out_dir, extra, uri, experiment, parent, init, **kwargs):
        parents.append(parent)
        return out_dir / name / "checkpoints" / "best.ckpt"

    monkeypatch.setattr(experts, "train_expert", fake_train)
    monkeypatch.setattr(experts.rank_zero_only, "rank", rank)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1", tracking_uri=uri,
                          experiment="ddp")
    found = MlflowClient(uri).get_experiment_by_name("ddp")
    runs = MlflowClient(uri).search_runs([found.experiment_id]) if found else []
    assert len(runs) == (1 if rank == 0 else 0)
    assert parents == [runs[0].info.run_id if rank == 0 else None]
    if rank == 0:  # regression: two parent runs of other data or steps looked the same (a training walkthrough)
        params = runs[0].data.params
        assert params["out_dir"] == str(tmp_path / "out") and params["start"] == "scratch"
    assert (tmp_path / "out" / "offline.yaml").is_file() == (rank == 0)


def test_init_from_checkpoint_copies_the_network_not_the_statistics(tmp_path):
    import torch

    from regnet_pl.experts import InitFromCheckpoint
    from regnet_pl.models.regnet import RegNet

    source = RegNet(input_size=(40, 120), width=0.125, max_rotation_deg=5, max_translation_m=0.5)
    source.set_normalization([0.1, 0.2, 0.3], 0.05)
    torch.save({"state_dict": source.state_dict()}, tmp_path / "e3.ckpt")
    target = RegNet(input_size=(40, 120), width=0.125, max_rotation_deg=2, max_translation_m=0.2)
    target.set_normalization([0.5, 0.5, 0.5], 0.07)
    InitFromCheckpoint(str(tmp_path / "e3.ckpt")).on_fit_start(None, target)
    for (name, a), b in zip(source.network.state_dict().items(), target.network.state_dict().values(),
                            strict=True):
        assert torch.equal(a, b), name
    assert torch.allclose(target.rgb_mean, torch.tensor([0.5, 0.5, 0.5]))
    assert float(target.depth_mean) == pytest.approx(0.07)
    assert target.hparams.max_rotation_deg == 2
    other = RegNet(input_size=(40, 160), width=0.125)
    with pytest.raises(ValueError, match=r"e3.ckpt does not fit this model \(Error\(s\) in loading"):
        InitFromCheckpoint(str(tmp_path / "e3.ckpt")).on_fit_start(None, other)
    # regression: a rig's other crop said only "size mismatch for network.fc1.weight" (a training walkthrough)
    torch.save({"state_dict": source.state_dict(), "hyper_parameters": dict(source.hparams)}, tmp_path / "e3.ckpt")
    with pytest.raises(ValueError, match=r"e3.ckpt does not fit this model: input_size \(40, 120\) there, \(40, 160\) "
                                         r"here \(input_size is data.crop × data.scale\): start from experts"):
        InitFromCheckpoint(str(tmp_path / "e3.ckpt")).on_fit_start(None, other)
    torch.save({"state_dict": {"other.weight": torch.zeros(1)}}, tmp_path / "foreign.ckpt")
    with pytest.raises(ValueError, match="foreign.ckpt lacks .* network weights"):
        InitFromCheckpoint(str(tmp_path / "foreign.ckpt")).on_fit_start(None, target)


def test_init_from_checkpoint_refuses_another_input_size_of_the_same_feature_grid_regression(tmp_path):
    """Experts trained at crop 352×1184 (input 88×296) fine-tuned at 320×1152 (80×288) without a word: both are 1×3
    after the strides, so fc1 loaded, where the docs say the first expert is refused, naming both sizes."""
    import torch

    from regnet_pl.experts import InitFromCheckpoint
    from regnet_pl.models.regnet import RegNet

    source = RegNet(input_size=(88, 296), width=0.125)
    torch.save({"state_dict": source.state_dict(), "hyper_parameters": dict(source.hparams)}, tmp_path / "e1.ckpt")
    with pytest.raises(ValueError, match=r"e1.ckpt does not fit this model: input_size \(88, 296\) there, \(80, 288\) "
                                         r"here \(input_size is data.crop × data.scale\): start from experts"):
        InitFromCheckpoint(str(tmp_path / "e1.ckpt")).on_fit_start(None, RegNet(input_size=(80, 288), width=0.125))
    InitFromCheckpoint(str(tmp_path / "e1.ckpt")).on_fit_start(None, RegNet(input_size=(88, 296), width=0.125))


def test_init_from_checkpoint_refuses_what_would_load_but_mean_another_thing_regression(tmp_path):
    """A cut-short copy was a 17-frame traceback; a euler checkpoint started a euler_range fit (same output size)
    without a word; model.rgb_weights was replaced by the checkpoint's RGB stream and still recorded."""
    import torch

    from regnet_pl.experts import InitFromCheckpoint
    from regnet_pl.models.regnet import RegNet

    source = RegNet(input_size=(40, 120), width=0.125, representation="euler")
    path = tmp_path / "e1.ckpt"
    torch.save({"state_dict": source.state_dict(), "hyper_parameters": dict(source.hparams)}, path)
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(path.read_bytes()[:2000])
    target = RegNet(input_size=(40, 120), width=0.125, representation="euler")
    with pytest.raises(ValueError, match=r"^InitFromCheckpoint: .*cut.ckpt: cannot read as a checkpoint "
                                         r"\(RuntimeError: PytorchStreamReader failed"):
        InitFromCheckpoint(str(cut)).on_fit_start(None, target)
    with pytest.raises(ValueError, match=r"e1.ckpt was trained for representation 'euler', this fit is for "
                                         r"'euler_range': its outputs mean other things"):
        InitFromCheckpoint(str(path)).on_fit_start(None, RegNet(input_size=(40, 120), width=0.125,
                                                                representation="euler_range"))
    with pytest.warns(UserWarning, match=r"e1.ckpt was trained with f = 100, this fit uses f = 40"):
        InitFromCheckpoint(str(path)).on_fit_start(None, RegNet(input_size=(40, 120), width=0.125,
                                                                representation="euler", f=40.0))
    with warnings.catch_warnings():  # a warm start of the next expert: f by range, the accuracy bench's recipe
        warnings.simplefilter("error")
        InitFromCheckpoint(str(path)).on_fit_start(None, RegNet(input_size=(40, 120), width=0.125, f=40.0,
                                                                representation="euler", max_rotation_deg=10))
    target.hparams.rgb_weights = "rgb.pt"  # as a fit given model.rgb_weights has it
    with pytest.warns(UserWarning, match=r"the RGB stream of .*e1.ckpt replaces model.rgb_weights \(rgb.pt\)"):
        InitFromCheckpoint(str(path)).on_fit_start(None, target)


def test_a_warm_start_from_a_batchnorm_expert_into_norm_none_is_refused_regression(tmp_path):
    """A model.norm=batch checkpoint started a norm=none fit without a word: its 135 BatchNorm weights were left out
    (unexpected keys) and the convolutions, trained to be followed by them, loaded; the other way was refused."""
    import torch

    from regnet_pl.experts import InitFromCheckpoint
    from regnet_pl.models.regnet import RegNet

    source = RegNet(input_size=(40, 120), width=0.125, norm="batch")
    torch.save({"state_dict": source.state_dict(), "hyper_parameters": dict(source.hparams)}, tmp_path / "bn.ckpt")
    with pytest.raises(ValueError, match=r"bn.ckpt has \d+ network weights this model lacks, e.g. network\..*norms.* "
                                         r"\(norm batch there, none here\)"):
        InitFromCheckpoint(str(tmp_path / "bn.ckpt")).on_fit_start(None, RegNet(input_size=(40, 120), width=0.125))
    InitFromCheckpoint(str(tmp_path / "bn.ckpt")).on_fit_start(None, RegNet(input_size=(40, 120), width=0.125,
                                                                            norm="batch"))


def test_experts_resume_skips_finished_experts_and_goes_on_with_the_interrupted_one(tiny_synthetic_root, tmp_path,
                                                                                   monkeypatch):
    """An interrupted `regnet experts` run, resumed, ends with the weights of an uninterrupted one: e1 is not
    trained again, e2 (warm-started from e1) goes on from its last.ckpt in its own MLflow run, without the warm
    start undoing the restored weights; changed settings are refused."""
    import torch
    from mlflow import MlflowClient

    from regnet_pl import experts, training
    from regnet_pl.models.regnet import RegNet

    crash = {"expert": None, "fit": None}

    def on_train_batch_end(self, outputs, batch, batch_idx):
        if crash["fit"] == crash["expert"] and self.global_step == 5:
            raise RuntimeError("interrupted")

    fits: list[str] = []
    real = training.run_lightning_cli

    def run_lightning_cli(argv, **kwargs):
        name = next(a for a in argv if a.startswith("--checkpoint.dirpath=")).split("/")[-2]
        fits.append(name + (" resumed" if any(a.startswith("--ckpt_path=") for a in argv) else ""))
        crash["fit"] = name
        return real(argv, **kwargs)

    monkeypatch.setattr(RegNet, "on_train_batch_end", on_train_batch_end)
    monkeypatch.setattr(training, "run_lightning_cli", run_lightning_cli)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    overrides = [f"--data.root={tiny_synthetic_root}", "--trainer.max_steps=5", "--trainer.val_check_interval=2",
                 "--trainer.check_val_every_n_epoch=null", "--trainer.enable_progress_bar=false"]

    def train(out: str, resume: bool = False, extra: tuple[str, ...] = ()) -> dict:
        return experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / out, only="e1,e2",
                                     overrides=[*overrides, *extra], tracking_uri=uri, experiment="resume",
                                     warm_start=True, resume=resume)

    def last(out: str, name: str) -> dict:
        return torch.load(tmp_path / out / name / "checkpoints" / "last.ckpt", weights_only=False)

    train("uninterrupted")
    crash["expert"] = "e2_10deg_1.0m"
    with pytest.raises(RuntimeError, match="interrupted"):
        train("interrupted")  # e1 finishes, e2 stops after step 5: its last.ckpt is from step 4
    crash["expert"] = None
    assert last("interrupted", "e2_10deg_1.0m")["global_step"] == 4
    e1 = (tmp_path / "interrupted" / "e1_20deg_1.5m" / "checkpoints" / "best.ckpt").read_bytes()
    with pytest.raises(ValueError, match="e1_20deg_1.5m .* other settings .*this command gives --trainer.max_steps=6"):
        train("interrupted", resume=True, extra=("--trainer.max_steps=6",))
    fits.clear()
    train("interrupted", resume=True)
    assert fits == ["e2_10deg_1.0m resumed"]
    assert (tmp_path / "interrupted" / "e1_20deg_1.5m" / "checkpoints" / "best.ckpt").read_bytes() == e1
    a, b = last("uninterrupted", "e2_10deg_1.0m"), last("interrupted", "e2_10deg_1.0m")
    assert a["global_step"] == b["global_step"] == 5
    assert [k for k in a["state_dict"] if not torch.equal(a["state_dict"][k], b["state_dict"][k])] == []

    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("resume").experiment_id])
    parents = sorted((r for r in runs if r.info.run_name == "experts"), key=lambda r: r.info.start_time)
    # regression: each resume opened a parent run of its own, and the interrupted one's stayed behind (RUNNING after
    # a kill): the uninterrupted run's and the interrupted one's, which both resumes went on in
    assert [r.info.status for r in parents] == ["FINISHED", "FINISHED"]
    children = {r.info.run_name: r for r in runs if r.data.tags.get("mlflow.parentRunId") == parents[-1].info.run_id}
    assert sorted(children) == ["e1_20deg_1.5m", "e2_10deg_1.0m"]  # the resumed invocation's parent holds both
    e2 = children["e2_10deg_1.0m"]
    assert e2.info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(e2.info.run_id, "train/loss")]
    assert max(steps) >= 4 and len([r for r in runs if r.info.run_name == "e2_10deg_1.0m"]) == 2

    # regression: another thread count was resumed without a word, and its experts matched no uninterrupted run
    threads = torch.get_num_threads()
    torch.set_num_threads(threads + 1)
    try:
        with pytest.raises(ValueError, match=rf"trained on {threads} torch threads, this command has {threads + 1}"):
            train("interrupted", resume=True)
    finally:
        torch.set_num_threads(threads)
    # regression: a fit by hand into an expert's folder was taken as the expert, on the word of its old fit.json
    e1_best = tmp_path / "interrupted" / "e1_20deg_1.5m" / "checkpoints" / "best.ckpt"
    e1_best.write_bytes((tmp_path / "uninterrupted" / "e1_20deg_1.5m" / "checkpoints" / "best.ckpt").read_bytes())
    with pytest.raises(ValueError, match=r"best.ckpt was written by MLflow run \w+, not by the fit .*fit.json records"):
        train("interrupted", resume=True)


def test_a_refused_experts_resume_says_what_was_and_what_is_asked_regression():
    """It read "trained with other settings (argument --trainer.max_steps=8; no argument --trainer.max_steps=6)"
    for a fit trained with 6 and a command giving 8."""
    from regnet_pl.experts import _differences

    old = {"configs": {"a.yaml": "1", "b.yaml": "2"}, "argv": ["fit", "--trainer.max_steps=6"]}
    new = {"configs": {"a.yaml": "1", "b.yaml": "3"}, "argv": ["fit", "--trainer.max_steps=8"]}
    assert _differences(old, new) == ("config b.yaml changed; it was trained with --trainer.max_steps=6; this command "
                                      "gives --trainer.max_steps=8")


@pytest.mark.parametrize("text", ["{", '{"key": [], "finished": false}', '{"finished": true}'])
def test_experts_resume_names_a_broken_fit_record(tmp_path, text):
    from regnet_pl import experts

    record = tmp_path / "out" / "e1_20deg_1.5m" / "fit.json"
    record.parent.mkdir(parents=True)
    record.write_text(text)
    with pytest.raises(ValueError, match=r"--resume: .*e1_20deg_1.5m/fit.json is not a fit record .*delete it"):
        experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1",
                              tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}", resume=True)


def test_experts_resume_without_a_fit_record_keeps_the_old_checkpoints_aside_and_ends_a_failed_runs_mlflow_run(
        tmp_path, monkeypatch, capsys):
    """A fit that fails before Lightning's logger exists (a bad argument) left its pre-made MLflow run RUNNING
    (found by a review)."""
    from mlflow import MlflowClient

    from regnet_pl import experts, training

    seen = []

    def bad_argument(argv, **kwargs):
        seen.append(argv)
        raise SystemExit(2)  # what jsonargparse does

    monkeypatch.setattr(training, "run_lightning_cli", bad_argument)
    ckpt = tmp_path / "out" / "e1_20deg_1.5m" / "checkpoints"
    ckpt.mkdir(parents=True)
    (ckpt / "last.ckpt").write_bytes(b"older")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    with pytest.raises(SystemExit):
        experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1", tracking_uri=uri,
                              experiment="x", resume=True)
    assert not any(a.startswith("--ckpt_path") for a in seen[0])
    kept = list(ckpt.parent.glob("checkpoints-before-*"))
    assert len(kept) == 1 and (kept[0] / "last.ckpt").read_bytes() == b"older" and not list(ckpt.glob("*.ckpt"))
    out = capsys.readouterr()
    # regression (a training walkthrough): a bad setting got "the same command with --resume goes on with it"
    assert "has no fit record" in out.out and "did not finish" not in out.err
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("x").experiment_id])
    assert {r.info.run_name: r.info.status for r in runs} == {"experts": "FAILED", "e1_20deg_1.5m": "FAILED"}


def test_a_resumed_experts_mlflow_run_is_the_interrupted_ones_if_the_store_has_it(tmp_path):
    """A resume with another tracking store (or after the run was deleted) crashed in set_tag (found by a review)."""
    from mlflow import MlflowClient

    from regnet_pl.experts import _expert_run

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    first = _expert_run(client, "x", "e1", {"regnet.expert": "e1"}, None)
    client.set_terminated(first, "FAILED")
    assert _expert_run(client, "x", "e1", {"mlflow.parentRunId": "p"}, first) == first
    run = client.get_run(first)
    assert run.info.status == "RUNNING" and run.data.tags["mlflow.parentRunId"] == "p"
    other = MlflowClient(f"sqlite:///{tmp_path / 'other.db'}")
    assert _expert_run(other, "x", "e1", {}, first) != first
    client.delete_run(first)
    assert _expert_run(client, "x", "e1", {}, first) != first


def test_a_synthetic_out_the_experts_do_not_train_on_is_refused_regression(tmp_path, monkeypatch):
    """conf/demo_example_720p.yaml changed synthetic.out alone: the demo generated the new drives, trained on
    conf/synthetic.yaml's data/synthetic (weights equal to make demo's, to the bit) and evaluated on the new ones."""
    monkeypatch.chdir(REPO)
    text = valid(synthetic="{out: data/other}", fit_configs="[conf/synthetic.yaml, conf/demo_fit.yaml]")
    with pytest.raises(ValueError, match=r"demo\.yaml: expert e1 would train on data\.root data/synthetic "
                                         r"\(conf/synthetic\.yaml\), not on the drives synthetic\.out writes "
                                         r"\(data/other\); add a config with data: \{root: data/other\}"):
        load_settings(_write(tmp_path / "demo.yaml", text))
    for experts in ("{e1: {}, e2: {data.root: data/other}}", "{e1: null, e2: {data: {root: data/other}}}"):
        text = valid(synthetic="{out: ./data/synthetic/}", experts=experts)
        with pytest.raises(ValueError, match=r"expert e2 would train on data\.root data/other \(experts: e2\), .*; "
                                             r"set experts: e2: data\.root to \./data/synthetic/, or leave it out"):
            load_settings(_write(tmp_path / "demo.yaml", text))
    # the same folder written another way, and experts that all train on out whatever the fit configs say
    text = valid(synthetic=f"{{out: {REPO / 'data' / 'synthetic'}}}")
    load_settings(_write(tmp_path / "demo.yaml", text))
    text = valid(synthetic="{out: data/other}", experts="{e1: {data.root: data/other}, e3: {data.root: data/other}}")
    load_settings(_write(tmp_path / "demo.yaml", text))
    data = _write(tmp_path / "data.yaml", "data: {root: data/other}\n")
    text = valid(synthetic="{out: data/other}", fit_configs=f"[conf/synthetic.yaml, {data}]")
    assert load_settings(_write(tmp_path / "demo.yaml", text))["synthetic"]["out"] == "data/other"


@pytest.mark.parametrize("args, expected", [
    (["--max-steps", "30"], ["--trainer.max_steps=30", "--trainer.max_epochs=-1"]),
    (["--max-steps", "30", "--max-epochs", "4"], ["--trainer.max_steps=30", "--trainer.max_epochs=4"]),
    (["--max-epochs", "4"], ["--trainer.max_epochs=4"]),
    ([], []),
])
def test_max_steps_alone_bounds_every_expert_by_its_steps_regression(monkeypatch, args, expected):
    """`regnet experts --max-steps 30` trained 20 steps: conf/synthetic.yaml's max_epochs: 10 came first."""
    from regnet_pl import experts

    seen = []
    monkeypatch.setattr(experts, "train_experts",
                        lambda configs, out, only, overrides, *a, **k: seen.append(overrides) or {})
    assert experts.main(["--data-config", str(REPO / "conf" / "synthetic.yaml"), *args]) == 0
    assert seen == [expected]


@pytest.mark.parametrize("code, advised", [(1, True), (2, False)])
def test_only_an_interrupted_expert_is_advised_to_resume(tmp_path, monkeypatch, capsys, code, advised):
    """Lightning ends a fit stopped by Ctrl-C with SystemExit(1); jsonargparse a bad setting with SystemExit(2)."""
    from regnet_pl import experts, training

    def stopped(argv, **kwargs):
        raise SystemExit(code)

    monkeypatch.setattr(training, "run_lightning_cli", stopped)
    with pytest.raises(SystemExit):
        experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1",
                              tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}", experiment="x")
    assert ("e1_20deg_1.5m did not finish; the same command with --resume" in capsys.readouterr().err) == advised


def test_the_cascade_files_take_the_representation_the_experts_were_trained_with_regression(tmp_path):
    """`regnet experts ... -- --model.representation=quaternion` wrote conf/smoke.yaml's dual_quaternion into the
    cascade files, and `regnet evaluate` refused the experts it had just trained."""
    import torch

    from regnet_pl.experts import _representation

    config = REPO / "conf" / "smoke.yaml"
    assert yaml.safe_load(config.read_text())["model"]["representation"] == "dual_quaternion"
    ckpts = [tmp_path / "e4.ckpt", tmp_path / "e5.ckpt"]
    assert _representation(ckpts, [config], []) == "dual_quaternion"  # nothing trained yet: the configs'
    assert _representation(ckpts, [config], ["--model.representation=quaternion"]) == "quaternion"
    assert _representation(ckpts, [config], ["--model.representation", "euler", "--seed_everything=1"]) == "euler"
    for path in ckpts:
        torch.save({"hyper_parameters": {"representation": "quaternion"}}, path)
    assert _representation(ckpts, [config], []) == "quaternion"  # trained: the checkpoints'
    (tmp_path / "cut.ckpt").write_bytes(b"PK")  # an unreadable one is left to the cascade's loading to name
    torch.save({"hyper_parameters": {}}, tmp_path / "old.ckpt")  # one that predates the key
    assert _representation([*ckpts, tmp_path / "cut.ckpt", tmp_path / "old.ckpt"], [config], []) == "quaternion"
    torch.save({"hyper_parameters": {"representation": "euler"}}, ckpts[1])
    assert _representation(ckpts, [config], []) is None  # they differ: each expert says its own


def test_a_fresh_fit_keeps_an_earlier_trainings_checkpoints_aside_regression(tiny_synthetic_root, tmp_path,
                                                                            monkeypatch, capsys):
    """A fit started afresh left the earlier training's best.ckpt / last.ckpt in place: stopped before its first
    checkpoint, `--resume` went on from the old last.ckpt and recorded the old weights as finished under the new
    settings, and a cascade file (or --fine-tune-from) named the old best.ckpt (found by a training review)."""
    import torch

    from regnet_pl import experts
    from regnet_pl.models.regnet import RegNet

    stop = {"now": False}

    def on_train_batch_end(self, outputs, batch, batch_idx):
        if stop["now"]:
            raise KeyboardInterrupt

    monkeypatch.setattr(RegNet, "on_train_batch_end", on_train_batch_end)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "out"
    base = [f"--data.root={tiny_synthetic_root}", "--trainer.max_steps=2", "--trainer.enable_progress_bar=false"]

    def train(*extra: str, resume: bool = False, only: str = "e1") -> dict:
        return experts.train_experts([REPO / "conf" / "smoke.yaml"], out, only=only, overrides=[*base, *extra],
                                     tracking_uri=uri, experiment="stale", resume=resume)

    def lr(path) -> float:
        return torch.load(path, weights_only=False)["hyper_parameters"]["lr"]

    first = train()["e1_20deg_1.5m"]
    assert lr(first) == 1e-4
    stop["now"] = True
    with pytest.raises(SystemExit):  # Lightning's answer to Ctrl-C
        train("--model.lr=0.01")  # stopped at its first step, before any checkpoint
    kept = list((out / "e1_20deg_1.5m").glob("checkpoints-before-*"))
    assert len(kept) == 1 and lr(kept[0] / first.name) == 1e-4
    assert "the checkpoints of its earlier training are now in" in capsys.readouterr().out
    stop["now"] = False
    again = train("--model.lr=0.01", resume=True)["e1_20deg_1.5m"]
    assert lr(again) == 0.01  # trained, not the earlier training's weights marked finished
    # an expert that is not trained now is named by the checkpoint its fit recorded
    train("--trainer.limit_val_batches=0", only="e2")
    cascade = yaml.safe_load((out / "offline.yaml").read_text())
    assert cascade["experts"][0] == str(again.relative_to(out))


@pytest.mark.parametrize("option, instead", [("--checkpoint.dirpath=ck", "give --out-dir"),
                                             ("--checkpoint.filename=x", "it is best.ckpt"),
                                             ("--ckpt_path=last", "--resume goes on")])
def test_the_checkpoint_options_regnet_experts_sets_are_refused_regression(tmp_path, option, instead):
    """`-- --checkpoint.dirpath=X` made every expert write X/best.ckpt: e1's weights were gone and the cascade
    named one file five times."""
    from regnet_pl import experts

    with pytest.raises(ValueError, match=rf"^{option.split('=')[0]} is set for each expert by regnet experts .*"
                                         rf"{instead}"):
        experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", overrides=[option],
                              tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert not (tmp_path / "out").exists() and not (tmp_path / "mlflow.db").exists()


def test_a_warm_start_without_the_previous_experts_checkpoint_is_refused_before_any_run(tmp_path):
    from regnet_pl import experts

    with pytest.raises(FileNotFoundError, match=r"warm start: e3_5deg_0.5m starts from e2_10deg_1.0m, which has no "
                                                r"checkpoint in .*: train it first, or add it to --only"):
        experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e3", warm_start=True,
                              tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert not (tmp_path / "mlflow.db").exists()


def test_a_warm_start_whose_later_expert_lacks_its_previous_checkpoint_is_refused_before_any_run_regression(
        tmp_path, monkeypatch):
    """`regnet experts --only e1,e3 --warm-start` without e2's checkpoint trained e1 in full, then failed at e3's fit
    start (InitFromCheckpoint: checkpoint not found) and left a FAILED run: only the first expert's start was
    checked beforehand."""
    from regnet_pl import experts

    trained, starts = [], {}

    def fake_train(name, cfg, configs, out_dir, extra, uri, experiment, parent, init, **kwargs):
        trained.append(name)
        starts[name] = init
        return out_dir / name / "checkpoints" / "best.ckpt"

    monkeypatch.setattr(experts, "train_expert", fake_train)
    with pytest.raises(FileNotFoundError, match=r"warm start: e3_5deg_0.5m starts from e2_10deg_1.0m, which has no "
                                                r"checkpoint in .*: train it first, or add it to --only"):
        experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1,e3", warm_start=True,
                              tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert trained == [] and not (tmp_path / "mlflow.db").exists()
    (tmp_path / "out" / "e2_10deg_1.0m" / "checkpoints").mkdir(parents=True)
    (tmp_path / "out" / "e2_10deg_1.0m" / "checkpoints" / "best.ckpt").write_bytes(b"")
    experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1,e3", warm_start=True,
                          tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert trained == ["e1_20deg_1.5m", "e3_5deg_0.5m"]
    # the first expert starts from scratch, e3 from e2's checkpoint (not from e1, trained just now)
    assert starts == {"e1_20deg_1.5m": None, "e3_5deg_0.5m": tmp_path / "out" / "e2_10deg_1.0m" / "checkpoints" /
                      "best.ckpt"}


def test_expert_configs_without_an_online_expert_write_no_online_cascade(tmp_path, monkeypatch, capsys):
    """It wrote `experts: []`, which no command can load."""
    import shutil

    from regnet_pl import experts

    mine = tmp_path / "mine"
    mine.mkdir()
    for path in sorted((REPO / "conf" / "experts").glob("e[12]_*.yaml")):
        shutil.copy(path, mine)
    monkeypatch.setattr(experts, "train_expert",
                        lambda name, *a, **k: tmp_path / "out" / name / "checkpoints" / "best.ckpt")
    experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", expert_dir=mine,
                          tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert (tmp_path / "out" / "offline.yaml").is_file() and not (tmp_path / "out" / "online.yaml").exists()
    assert "no online.yaml" in capsys.readouterr().err


def test_fine_tuning_into_the_folder_it_starts_from_is_refused_regression(tmp_path):
    """--out-dir defaults to runs/experts: `--fine-tune-from runs/experts` alone moved the checkpoints it was to
    start from aside, then failed at the fit's start (found by a review)."""
    from regnet_pl import experts

    with pytest.raises(ValueError, match=r"--fine-tune-from .* is the --out-dir: give the fine-tuned experts a folder"):
        experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "runs" / "experts",
                              fine_tune_from=tmp_path / "runs" / ".." / "runs" / "experts",
                              tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert not (tmp_path / "mlflow.db").exists()


@pytest.mark.parametrize("argv, message", [
    (["--steps-scale", "inf"], "--steps-scale must be a number > 0, got inf"),
    (["--steps-scale", "0"], "--steps-scale must be a number > 0, got 0.0"),  # an OverflowError after the drives
    # regression: -1 was refused after the five experts had trained, 0 silently took the settings' passes
    (["--passes", "-1"], "--passes must be between 1 and the 100 rows of"),
    (["--passes", "0"], "--passes must be between 1 and the 100 rows of"),
    (["--passes", "101"], "--passes must be between 1 and the 100 rows of"),
])
def test_bad_demo_arguments_are_refused_before_anything_runs(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(REPO)  # the settings' relative paths
    monkeypatch.setattr("regnet_pl.demo.run_demo", lambda *a, **k: pytest.fail("the demo ran"))
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_a_demo_stopped_by_ctrl_c_during_training_says_how_to_resume_regression(monkeypatch, capsys, terminal_sigint):
    """Lightning ends a fit it interrupts with SystemExit(1), which passed the demo's KeyboardInterrupt handler:
    a Ctrl-C'd demo exited 130 without its `--resume` hint (it came only for a Ctrl-C outside training)."""
    import os
    import signal
    import sys

    from regnet_pl.cli import main as regnet

    def stopped_fit(*args, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGINT)  # what a terminal sends, through the handler regnet installs
            pytest.fail("no KeyboardInterrupt")
        except KeyboardInterrupt:
            sys.exit(1)  # what Lightning's trainer does with it

    monkeypatch.chdir(REPO)
    monkeypatch.setattr("regnet_pl.demo.run_demo", stopped_fit)
    assert regnet(["demo"]) == 130
    assert "the same command with --resume (make demo DEMO_ARGS=--resume)" in capsys.readouterr().err

    def own_exit(*args, **kwargs):
        sys.exit(1)  # no Ctrl-C: not an interruption, and no hint

    monkeypatch.setattr("regnet_pl.demo.run_demo", own_exit)
    with pytest.raises(SystemExit) as exit_:
        regnet(["demo"])
    assert exit_.value.code == 1
    assert "--resume" not in capsys.readouterr().err


def test_experts_run_in_another_folder_say_where_the_default_preset_was_looked_for_regression(tmp_path, monkeypatch,
                                                                                               capsys):
    """From outside the checkout the default --preset failed as "config not found: conf/cpu_small.yaml"."""
    from regnet_pl.experts import main as experts_main

    monkeypatch.chdir(tmp_path)
    assert experts_main(["--data-config", str(REPO / "conf" / "synthetic.yaml"), "--max-steps", "1"]) == 2
    assert capsys.readouterr().err == (
        f"regnet experts: error: conf/cpu_small.yaml: config not found in {tmp_path} (conf/ is regnet-pl's own: run "
        "the command in its checkout, or give the file's path)\n")


def test_the_experts_demo_parent_and_expert_runs_record_the_checkout_and_versions_regression(tmp_path, monkeypatch):
    """Only a plain fit's run named a git commit (MLflow's own tag): `regnet experts`' and `regnet demo`'s parent
    runs and the expert runs made beforehand had none, and no run said the library versions."""
    from mlflow import MlflowClient

    from regnet_pl import experts
    from regnet_pl.demo import run_demo
    from regnet_pl.tracking import provenance_tags

    def fake_train(name, cfg, configs, out_dir, *args, **kwargs):
        return out_dir / name / "checkpoints" / "best.ckpt"

    monkeypatch.setattr(experts, "train_expert", fake_train)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1", tracking_uri=uri,
                          experiment="x")
    first = experts._expert_run(client, "x", "e1", {}, None)
    client.set_tag(first, "regnet.git_commit", "an older checkout's")
    assert experts._expert_run(client, "x", "e1", {}, first) == first  # a resume goes on with this checkout

    def stop(*args, **kwargs):
        raise RuntimeError("stop after the parent run is made")

    monkeypatch.setattr(experts, "train_experts", stop)
    monkeypatch.setattr("regnet_pl.data.synthetic.generate", lambda *args, **kwargs: None)
    monkeypatch.chdir(REPO)
    settings = load_settings(REPO / "conf" / "demo.yaml")
    settings.pop("torch_threads", None)  # the test's process keeps its own
    with pytest.raises(RuntimeError, match="stop after"):
        run_demo(settings, tracking_uri=uri, experiment="demo")
    runs = client.search_runs([client.get_experiment_by_name(name).experiment_id for name in ("x", "demo")])
    assert sorted(r.info.run_name for r in runs) == ["demo", "e1", "experts"]
    for run in runs:
        assert provenance_tags().items() <= run.data.tags.items(), run.info.run_name


def test_an_expert_resumed_into_a_new_mlflow_run_is_taken_as_finished_on_the_next_resume_regression(
        tiny_synthetic_root, tmp_path, monkeypatch):
    """Resumed into another store (a new run), the finished record kept only the new run, and the next --resume
    refused the expert's best.ckpt, which the first run had written, as another fit's."""
    from regnet_pl import experts
    from regnet_pl.models.regnet import RegNet

    crash = {"on": True}

    def on_train_batch_end(self, outputs, batch, batch_idx):
        if crash["on"] and self.global_step == 5:
            raise RuntimeError("interrupted")

    monkeypatch.setattr(RegNet, "on_train_batch_end", on_train_batch_end)
    # best.ckpt stays the first validation's (step 2), written in the first run
    overrides = [f"--data.root={tiny_synthetic_root}", "--trainer.max_steps=6", "--trainer.val_check_interval=2",
                 "--trainer.check_val_every_n_epoch=null", "--trainer.enable_progress_bar=false",
                 "--checkpoint.monitor=step", "--checkpoint.mode=min"]

    def train(store: str, resume: bool) -> dict:
        return experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1", overrides=overrides,
                                     tracking_uri=f"sqlite:///{tmp_path / store}", resume=resume)

    with pytest.raises(RuntimeError, match="interrupted"):
        train("a.db", resume=False)
    crash["on"] = False
    first = train("b.db", resume=True)  # a store without the interrupted run: a new one goes on
    assert train("b.db", resume=True) == first
    # regression: a finished command's parent run was taken over by the next (with another --only, say its params)
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path / 'b.db'}")
    runs = client.search_runs([client.get_experiment_by_name("regnet-experts").experiment_id])
    assert [r.info.status for r in runs if r.info.run_name == "experts"] == ["FINISHED", "FINISHED"]


def test_every_expert_records_the_commands_thread_count_not_the_one_ddp_left_regression(tiny_synthetic_root, tmp_path,
                                                                                       monkeypatch):
    """Lightning's DDP lowers torch's threads in the process during a fit: e2's record read 1 where e1's read 2,
    and the resume of the same command was refused as one "on other threads"."""
    import json

    import torch

    from regnet_pl import experts, training

    real = training.run_lightning_cli

    def like_ddp(argv, **kwargs):
        cli = real(argv, **kwargs)
        torch.set_num_threads(1)  # what _set_num_threads_if_needed does for DDP when OMP_NUM_THREADS is unset
        return cli

    monkeypatch.setattr(training, "run_lightning_cli", like_ddp)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        experts.train_experts([REPO / "conf" / "smoke.yaml"], tmp_path / "out", only="e1,e2",
                              overrides=[f"--data.root={tiny_synthetic_root}", "--trainer.max_steps=1",
                                         "--trainer.enable_progress_bar=false"],
                              tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    finally:
        torch.set_num_threads(threads)
    records = [json.loads((tmp_path / "out" / n / "fit.json").read_text()) for n in ("e1_20deg_1.5m", "e2_10deg_1.0m")]
    assert [r["key"]["threads"] for r in records] == [2, 2]


def test_a_resume_of_other_experts_leaves_the_interrupted_parent_run_unfinished_regression(tmp_path, monkeypatch):
    """`regnet experts` killed in e3, then `--resume --only e2`: the new command went on in the killed one's parent run
    (whose immutable param names all five experts) and ended it FINISHED, though e3-e5 never trained; the next full
    `--resume` then opened a parent of its own."""
    from mlflow import MlflowClient

    from regnet_pl import experts

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)

    def fake_train(name, cfg, configs, out_dir, extra, tracking_uri, experiment, parent_run_id, init, resume=False,
                   **kwargs):
        # what train_expert leaves behind: fit.json naming the expert's run, which is under the parent run
        record = out_dir / name / experts.FIT_RECORD
        if resume and record.is_file():
            run_id = json.loads(record.read_text())["run_id"]
            client.set_tag(run_id, "mlflow.parentRunId", parent_run_id)
        else:
            run_id = experts.new_run(client, experiment, name, {"mlflow.parentRunId": parent_run_id})
            record.parent.mkdir(parents=True, exist_ok=True)
            record.write_text(json.dumps({"key": {}, "run_id": run_id, "finished": False}))
        if name.startswith("e3") and not resume:
            raise KeyboardInterrupt
        return out_dir / name / "checkpoints" / "best.ckpt"

    monkeypatch.setattr(experts, "train_expert", fake_train)
    train = dict(configs=[REPO / "conf" / "smoke.yaml"], out_dir=tmp_path / "out", tracking_uri=uri, experiment="x")
    with pytest.raises(KeyboardInterrupt):
        experts.train_experts(**train)
    experts.train_experts(**train, only="e2", resume=True)

    def parents() -> dict[str, str]:
        runs = client.search_runs([client.get_experiment_by_name("x").experiment_id])
        return {r.data.params["experts"]: r.info.status for r in runs if r.info.run_name == "experts"}

    everyone = ", ".join(experts.expert_configs())
    assert parents() == {everyone: "FAILED", "e2_10deg_1.0m": "FINISHED"}
    experts.train_experts(**train, resume=True)  # the same experts: it goes on in the interrupted one's run
    assert parents() == {everyone: "FINISHED", "e2_10deg_1.0m": "FINISHED"}


def _stages(angles: list[float]) -> list[dict]:
    return [{"index": i, "name": f"s{i}", "single": {"angle_deg_mean": a, "translation_m_mean": a},
             "filtered": None} for i, a in enumerate(angles)]


@pytest.mark.parametrize("case", ["plain", "scaled"])
def test_run_demo_hands_each_setting_to_its_step_and_logs_under_one_parent_run(tmp_path, monkeypatch, capsys, case):
    """The demo's wiring with its three steps stubbed: what each is called with, the parent run and its metrics,
    and --strict's verdict (the slow end-to-end test runs the steps for real)."""
    from mlflow import MlflowClient

    from regnet_pl import experts
    from regnet_pl.cascade import Cascade
    from regnet_pl.demo import run_demo

    calls: dict[str, list] = {"generate": [], "train": [], "evaluate": []}
    monkeypatch.setattr("regnet_pl.data.synthetic.generate", lambda out, **kw: calls["generate"].append((out, kw)))
    monkeypatch.setattr(experts, "train_experts", lambda *a, **kw: calls["train"].append((a, kw)))
    monkeypatch.setattr(Cascade, "from_yaml", classmethod(lambda cls, path: ("cascade", path)))
    falls = case == "plain"

    def evaluate(cascade, cascade_file, data, perturbations, **kw):
        calls["evaluate"].append((cascade, cascade_file, data, perturbations, kw))
        return {"stages": _stages([3.0, 2.0, 1.0] if falls else [3.0, 4.0, 1.0])}

    monkeypatch.setattr("regnet_pl.evaluation.evaluate", evaluate)
    monkeypatch.setattr(torch, "set_num_threads", calls.setdefault("threads", []).append)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    settings = {
        "synthetic": {"out": str(tmp_path / "data"), "workers": 2,
                      "sets": [{"drives": 3, "date": "2011_09_26"}, {"frames": 7, "date": "2011_09_28"}]},
        "fit_configs": ["a.yaml", "b.yaml"],
        "experts": {"e1": {"trainer.max_steps": 17}, "e2": {"trainer.max_steps": 4}, "e3_5deg_0.5m": None},
        "warm_start": True, "fine_tune_from": "old/experts", "torch_threads": 3,
        "out_dir": str(tmp_path / "out"),
        "evaluate": {"data": ["d1", "d2"], "perturbations": "p.csv", "passes": 4,
                     **({"filter": "none"} if case == "plain" else {})},
        "tracking_uri": "sqlite:///not-this.db", "experiment": "not-this",
    }
    if case == "scaled":
        settings["evaluate"]["batch_size"] = 5
    scale, passes = (1.0, None) if case == "plain" else (0.1, 2)
    resume = case == "scaled"
    client = MlflowClient(uri)
    if resume:  # logs on in the interrupted demo's parent run
        interrupted = experts.new_run(client, "demo-x", "demo", {"regnet.kind": "demo"})
        client.set_terminated(interrupted, "KILLED")
        monkeypatch.setattr(experts, "earlier_parent", lambda client, out, names, kind: calls.setdefault(
            "earlier", []).append((out, names, kind)) or interrupted)
    code = run_demo(settings, steps_scale=scale, passes=passes, tracking_uri=uri, experiment="demo-x", strict=True,
                    resume=resume)
    assert code == (0 if falls else 1)
    assert ("did NOT fall" in capsys.readouterr().out) is not falls
    assert calls["threads"] == [3]
    data = tmp_path / "data"
    assert calls["generate"] == [(data, {"progress": True, "workers": 2, "drives": 3, "date": "2011_09_26"}),
                                 (data, {"progress": True, "workers": 2, "frames": 7, "date": "2011_09_28"})]
    (parent,) = client.search_runs([client.get_experiment_by_name("demo-x").experiment_id])
    assert parent.info.run_name == "demo" and parent.info.status == "FINISHED"
    if resume:
        assert parent.info.run_id == interrupted
        assert calls["earlier"] == [(tmp_path / "out" / "experts", EXPERTS, "demo")]
    assert {f"demo/{k}" for k in ("synthetic_s", "training_s", "evaluation_s", "total_s")} <= set(parent.data.metrics)
    ((args, kw),) = calls["train"]
    assert args == ([Path("a.yaml"), Path("b.yaml")], tmp_path / "out" / "experts")
    e1, e2 = (17, 4) if case == "plain" else (2, 1)  # rounded, and at least one step
    assert kw == {"only": "e1_20deg_1.5m,e2_10deg_1.0m,e3_5deg_0.5m", "cascade_dir": tmp_path / "out",
                  "tracking_uri": uri, "experiment": "demo-x", "parent_run_id": parent.info.run_id,
                  "per_expert_overrides": {"e1_20deg_1.5m": [f"--trainer.max_steps={e1}"],
                                           "e2_10deg_1.0m": [f"--trainer.max_steps={e2}"], "e3_5deg_0.5m": []},
                  "warm_start": True, "fine_tune_from": "old/experts", "resume": resume}
    ((cascade, cascade_file, drives, perturbations, kw),) = calls["evaluate"]
    offline = tmp_path / "out" / "offline.yaml"
    assert cascade == ("cascade", offline) and cascade_file == offline
    assert drives == [str(data / "d1"), str(data / "d2")] and perturbations == Path("p.csv")
    assert kw == {"passes": 4 if passes is None else passes, "filter_method": None if case == "plain" else "median",
                  "batch_size": 16 if case == "plain" else 5, "out": tmp_path / "out" / "results.json",
                  "tracking_uri": uri, "experiment": "demo-x", "run_name": "evaluate offline",
                  "parent_run_id": parent.info.run_id}
    if not falls:  # only --strict makes an error that does not fall a failure
        assert run_demo(settings, steps_scale=scale, passes=passes, tracking_uri=uri, experiment="demo-x") == 0


def test_run_demo_ends_its_parent_run_failed_when_a_step_fails_and_names_an_unknown_expert(tmp_path, monkeypatch):
    from mlflow import MlflowClient

    from regnet_pl.demo import run_demo

    monkeypatch.setattr("regnet_pl.data.synthetic.generate", lambda out, **kw: pytest.fail("drives made"))
    settings = {"synthetic": {"out": "d"}, "fit_configs": ["a.yaml"], "experts": {"e9": {}}, "out_dir": "o",
                "evaluate": {"data": ["x"], "perturbations": "p.csv"}}
    (tmp_path / "a-file").touch()
    with pytest.raises(ValueError, match="cannot open the MLflow tracking store"):  # before the drives
        run_demo(settings, tracking_uri=f"sqlite:///{tmp_path / 'a-file' / 'mlflow.db'}")
    monkeypatch.setattr("regnet_pl.data.synthetic.generate", lambda out, **kw: None)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    with pytest.raises(ValueError, match="experts: no expert 'e9'; known: e1_20deg_1.5m, e2_10deg_1.0m"):
        run_demo(settings, tracking_uri=uri, experiment="demo-x")
    client = MlflowClient(uri)
    (parent,) = client.search_runs([client.get_experiment_by_name("demo-x").experiment_id])
    assert parent.info.status == "FAILED"
