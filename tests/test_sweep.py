"""`regnet sweep`: the smoke study end to end (Optuna journal + MLflow sqlite in a temp folder), resume,
pruned and failed trials, the grid sampler, and strict sweep-file validation."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import mlflow
import optuna
import pytest
import torch
import yaml
from optuna.trial import TrialState

from regnet_pl import sweep as sweep_module
from regnet_pl.data.decalibration import fixed_decalibrations, write_perturbations
from regnet_pl.data.synthetic.cli import main as synth_main
from regnet_pl.models.regnet import RegNet
from regnet_pl.sweep import (
    CoverGridSampler,
    fail_dead_trials,
    gpu_shares,
    load_sweep,
    main,
    open_storage,
    redact,
    summarize,
)

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "sweeps" / "smoke.yaml"
PLOTS = {"optimization_history.png", "param_importances.png", "rotation_mae_vs_step.png"}


def smoke_sweep(path: Path, data_root: Path, **changes) -> Path:
    """sweeps/smoke.yaml on ``data_root``, absolute config paths, top-level keys replaced by ``changes``."""
    sweep = yaml.safe_load(SMOKE.read_text())
    sweep["fit"]["configs"] = [str(REPO / c) for c in sweep["fit"]["configs"]]
    sweep["fit"]["overrides"]["data.root"] = str(data_root)
    sweep.update(changes)
    path.write_text(yaml.safe_dump(sweep, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A working directory holding the tiny synthetic drives, mlflow.db, journals and runs/."""
    root = tmp_path_factory.mktemp("sweep")
    assert synth_main(["--out", str(root / "data"), "--drives", "2", "--frames", "4", "--seed", "0",
                       "--preset", "tiny", "--quiet"]) == 0
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)  # MLflow's artifacts (./mlruns) and the trials' runs/ stay in the temp folder
        yield root


def tracking(work: Path) -> str:
    return f"sqlite:///{work / 'mlflow.db'}"


def run_sweep(work: Path, sweep: Path, study: str, *extra: str) -> int:
    return main(["--config", str(sweep), "--storage", str(work / f"{study}.journal"), "--study-name", study,
                 "--tracking-uri", tracking(work), *extra])


def load(work: Path, study: str) -> optuna.Study:
    return optuna.load_study(study_name=study, storage=open_storage(str(work / f"{study}.journal")))


def runs(work: Path, study: str) -> tuple[mlflow.entities.Run, list[mlflow.entities.Run]]:
    client = mlflow.MlflowClient(tracking(work))
    experiment = client.get_experiment_by_name(study)
    found = client.search_runs([experiment.experiment_id])
    parents = [r for r in found if r.data.tags.get("regnet.role") == "study"]
    assert len(parents) == 1, "one parent run per study"
    children = [r for r in found if r.data.tags.get("regnet.role") == "trial"]
    return parents[0], children


@pytest.fixture(scope="module")
def smoke(work):
    sweep = smoke_sweep(work / "smoke.yaml", work / "data")
    assert run_sweep(work, sweep, "smoke") == 0
    return sweep


def test_smoke_sweep_completes_its_trials(work, smoke):
    study = load(work, "smoke")
    assert [t.state for t in study.trials] == [TrialState.COMPLETE] * 3
    assert all(t.value > 0 for t in study.trials)
    assert len({t.params["model.representation"] for t in study.trials}) >= 2


def test_mlflow_holds_parent_and_child_runs(work, smoke):
    client = mlflow.MlflowClient(tracking(work))
    parent, children = runs(work, "smoke")
    assert parent.info.status == "FINISHED"
    assert PLOTS | {"trials.csv", "sweep.yaml"} <= {a.path for a in client.list_artifacts(parent.info.run_id)}
    assert parent.data.metrics["trials_complete"] == 3
    assert parent.data.tags["best_run_id"] in {c.info.run_id for c in children}

    trials = {t.user_attrs["mlflow_run_id"]: t for t in load(work, "smoke").trials}
    assert sorted(c.info.run_id for c in children) == sorted(trials)
    for child in children:
        trial = trials[child.info.run_id]
        params = child.data.params
        assert child.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert child.info.status == "FINISHED"
        assert params["representation"] == trial.params["model.representation"]
        assert float(params["f"]) == pytest.approx(trial.params["model.f"])
        assert float(params["lr"]) == pytest.approx(trial.params["model.lr"])
        assert params["range"] == trial.params["range"]
        expert_range = (float(params["max_rotation_deg"]), float(params["max_translation_m"]))
        assert params["range"] == {(20, 1.5): "20deg/1.5m", (10, 1.0): "10deg/1m"}[expert_range]
        # the metric names `regnet fit` logs, with one value per validation epoch
        history = client.get_metric_history(child.info.run_id, "val/rotation_mae_deg")
        assert len(history) == 2
        # the trial's value is that of its checkpoint, the best validation; the last one is kept beside it
        assert trial.value == pytest.approx(min(m.value for m in history))
        assert trial.user_attrs["last_value"] == pytest.approx(child.data.metrics["val/rotation_mae_deg"])
        # regressions: the table showed the last validation, not the trial's value; the names said only trial-NNN
        assert child.data.metrics["optuna/value"] == pytest.approx(trial.value)
        assert child.info.run_name.startswith(f"trial-{trial.number:03d} representation={params['representation']} "
                                              f"f={trial.params['model.f']:.3g} ")
        assert client.get_metric_history(child.info.run_id, "train/loss")
        assert "val/translation_mae_m" in child.data.metrics
        # regression: the trial's saved config named its run, so `regnet fit --config` of it logged into the trial
        saved = yaml.safe_load((work / "runs" / "sweeps" / "smoke" / f"trial-{trial.number:03d}" / "config.yaml")
                               .read_text())["trainer"]["logger"]["init_args"]
        assert saved["run_id"] is None and saved["experiment_name"] == "smoke"
        assert child.data.tags["regnet.torch_threads"] == str(torch.get_num_threads())  # the weights follow it


def test_the_study_and_trial_runs_record_the_checkout_and_versions_regression(work, smoke):
    """A sweep's parent and trial runs (made before their fits) named no git commit and no library versions."""
    from regnet_pl.tracking import provenance_tags

    parent, children = runs(work, "smoke")
    for run in [parent, *children]:
        assert provenance_tags().items() <= run.data.tags.items()


def test_a_trials_run_name_says_what_it_drew_within_a_length():
    from regnet_pl.sweep import trial_run_name

    drawn = {"model.representation": "quaternion", "model.lr": 0.000123456, "range": [20, 1.5], "seed_everything": 1}
    assert trial_run_name(3, drawn) == "trial-003 representation=quaternion lr=0.000123 range=20/1.5 seed_everything=1"
    long = trial_run_name(12, {f"model.p{i}": "x" * 20 for i in range(10)})
    assert len(long) == 120 and long.startswith("trial-012 p0=") and long.endswith("…")
    # euler_range never uses f: its value would tell runs apart that trained the same network
    assert trial_run_name(4, {"model.representation": "euler_range", "model.f": 1000.0}) == \
        "trial-004 representation=euler_range"
    assert trial_run_name(5, {"model.representation": "quaternion", "model.f": 1000.0}) == \
        "trial-005 representation=quaternion f=1e+03"


def test_sweeping_f_over_euler_range_warns(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    sweep = smoke_sweep(tmp_path / "f.yaml", tmp_path, sampler={"type": "grid"},
                        space={"model.representation": {"choice": ["euler_range", "quaternion"]},
                               "model.f": {"choice": [10.0, 1000.0]}})
    with pytest.warns(UserWarning, match=r"space.model.f: euler_range never uses f .* train the same network"):
        load_sweep(sweep)


def test_a_sweep_gives_no_optuna_experimental_warning_regression(work):
    """fail_stale_trials's ExperimentalWarning was printed by every worker of every sweep."""
    sweep = smoke_sweep(work / "quiet.yaml", work / "data", n_trials=1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert run_sweep(work, sweep, "quiet") == 0
    assert [str(w.message) for w in caught if issubclass(w.category, optuna.exceptions.ExperimentalWarning)] == []


def test_second_invocation_resumes_the_study(work):
    sweep = smoke_sweep(work / "resume.yaml", work / "data", n_trials=1)
    assert run_sweep(work, sweep, "resume") == 0
    assert run_sweep(work, sweep, "resume") == 0  # the budget is reached: nothing new
    assert len(load(work, "resume").trials) == 1
    assert run_sweep(work, sweep, "resume", "--n-trials", "2") == 0
    study = load(work, "resume")
    assert [(t.number, t.state) for t in study.trials] == [(0, TrialState.COMPLETE), (1, TrialState.COMPLETE)]
    # regression: the resumed run's sampler started over from the seed and trained trial 0's values again
    assert study.trials[1].params != study.trials[0].params
    parent, children = runs(work, "resume")
    assert len(children) == 2
    assert parent.data.tags["sweep.n_trials"] == "2"
    # each trial records the sampler seed that drew it: the file's for the new study, a derived one on resume
    assert study.trials[0].user_attrs["sampler_seed"] == 2
    assert study.trials[1].user_attrs["sampler_seed"] == sweep_module.worker_seed(load_sweep(sweep), None, 0, 1)
    assert {c.data.tags["optuna.sampler_seed"] for c in children} == {
        str(t.user_attrs["sampler_seed"]) for t in study.trials}
    # regression: the parent's tag showed the file's seed when --seed replaced it
    assert run_sweep(work, sweep, "resume", "--n-trials", "3", "--seed", "7") == 0
    assert json.loads(runs(work, "resume")[0].data.tags["sweep.sampler"])["seed"] == 7


def test_workers_and_resumed_runs_draw_seeds_of_their_own(monkeypatch):
    monkeypatch.chdir(REPO)  # the sweeps' fit configs are relative to it
    sweep = load_sweep(SMOKE)  # sampler seed 2
    assert sweep_module.worker_seed(sweep, None, 0, 0) == 2  # a new study draws what its file says
    assert sweep_module.worker_seed(sweep, 7, 0, 0) == 7
    seeds = {sweep_module.worker_seed(sweep, s, i, n) for s in (0, 1) for i in (0, 1) for n in (0, 3)}
    assert len(seeds) == 8  # seed + index gave worker 1 of --seed 0 the seed of worker 0 of --seed 1
    assert sweep_module.worker_seed(sweep, 0, 1, 3) == sweep_module.worker_seed(sweep, 0, 1, 3)
    unseeded = load_sweep(REPO / "sweeps" / "representations.yaml")
    assert unseeded.sampler_args.get("seed") is None and sweep_module.worker_seed(unseeded, None, 1, 5) is None


def _exited_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_trial_left_running_by_a_killed_worker_does_not_block_the_resumed_study_regression(work):
    """A worker killed mid-trial (SIGKILL, out of memory) left its trial RUNNING in the journal file for good: it
    held the budget's place, so every resume started one surplus trial that failed at once, and its MLflow run
    stayed RUNNING."""
    sweep = smoke_sweep(work / "killed.yaml", work / "data", n_trials=1)
    client = mlflow.MlflowClient(tracking(work))
    study = optuna.create_study(study_name="killed", storage=open_storage(str(work / "killed.journal")))
    stale = study.ask()
    stale.set_user_attr("worker", f"{socket.gethostname()}:{_exited_pid()}")
    experiment = client.create_experiment("killed-trials")
    run_id = client.create_run(experiment).info.run_id
    stale.set_user_attr("mlflow_run_id", run_id)

    assert run_sweep(work, sweep, "killed") == 0
    assert [t.state for t in load(work, "killed").trials] == [TrialState.FAIL, TrialState.COMPLETE]
    run = client.get_run(run_id)
    assert run.info.status == "FAILED" and run.data.tags["optuna.state"] == "FAIL"
    assert "exited during the trial" in run.data.tags["error"]


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_a_trial_failed_by_the_heartbeat_ends_its_mlflow_run_regression(tmp_path):
    """A worker on another machine that died left its trial to the RDB's heartbeat, which failed it, but its MLflow
    run stayed RUNNING for good."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    run_id = client.create_run(client.create_experiment("stale")).info.run_id
    storage = open_storage(f"sqlite:///{tmp_path / 'optuna.db'}", on_stale=sweep_module._on_stale(uri))
    storage.grace_period = 1  # 180 s in use
    study = optuna.create_study(study_name="stale", storage=storage)
    trial = study.ask()
    trial.set_user_attr("mlflow_run_id", run_id)
    trial.set_user_attr("worker", "elsewhere:123")
    storage.record_heartbeat(trial._trial_id)
    time.sleep(2.5)  # SQLite's clock has whole seconds
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)  # what study.optimize does before each trial
    assert study.trials[0].state == TrialState.FAIL
    run = client.get_run(run_id)
    assert run.info.status == "FAILED" and run.data.tags["optuna.state"] == "FAIL"
    assert run.data.tags["error"] == "worker elsewhere:123 stopped sending heartbeats"


def test_a_new_study_of_an_old_name_gets_its_own_parent_run_regression(tmp_path):
    """The parent run was found by the study's name: a study started afresh (its journal file deleted, or in
    another storage) went on in the old one's parent run, overwriting its metrics and artifacts."""
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = sweep_module.experiment_id(client, "twin")
    keys = []
    for journal in ("a.journal", "b.journal"):
        study, key = sweep_module.open_study(open_storage(str(tmp_path / journal)), "twin", "minimize")
        assert sweep_module.open_study(open_storage(str(tmp_path / journal)), "twin", "minimize")[1] == key
        keys.append(key)
    first, second = (sweep_module.parent_run(client, exp, "twin", k) for k in keys)
    assert first != second and sweep_module.parent_run(client, exp, "twin", keys[0]) == first


def test_a_worker_killed_during_the_command_is_summarised_as_failed_not_running_regression(work, monkeypatch,
                                                                                         capsys):
    """With --workers 2, a worker killed mid-trial left it RUNNING; the summary said "1 running (... until its
    heartbeat's 3 minutes are up: run the command again then)", though its worker was gone and a rerun at once
    fails it."""
    sweep = smoke_sweep(work / "died.yaml", work / "data", n_trials=1)

    def killed_worker(argv, workers, parent_id, secrets):
        study = optuna.load_study(study_name="died", storage=open_storage(str(work / "died.journal")))
        study.ask().set_user_attr("worker", f"{socket.gethostname()}:{_exited_pid()}")
        return -9

    monkeypatch.setattr(sweep_module, "_spawn", killed_worker)
    assert run_sweep(work, sweep, "died", "--workers", "2") == -9
    err = capsys.readouterr().err
    assert "0 complete, 0 pruned, 1 failed" in err and "running" not in err.split("study 'died': ")[-1]
    assert [t.state for t in load(work, "died").trials] == [TrialState.FAIL]
    parent, _ = runs(work, "died")
    assert parent.info.status == "FAILED"


def test_only_the_trials_of_exited_workers_of_this_machine_are_failed(tmp_path):
    study = optuna.create_study()
    workers = [f"{socket.gethostname()}:{_exited_pid()}", f"{socket.gethostname()}:{os.getpid()}",
               f"another-host:{_exited_pid()}", "", "not a worker"]
    for worker in workers:
        study.ask().set_user_attr("worker", worker)
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert fail_dead_trials(study, study._storage, client) == [0]
    assert [t.state for t in study.trials] == [TrialState.FAIL] + [TrialState.RUNNING] * 4


@pytest.mark.parametrize("where", ["run_worker", "summarize"])
def test_the_parent_run_is_failed_when_the_sweep_raises_regression(work, monkeypatch, where):
    """Any error but Ctrl-C left the parent run FINISHED; one in the summary left it RUNNING."""
    sweep = smoke_sweep(work / f"raises_{where}.yaml", work / "data", n_trials=1)

    def fail(*args, **kwargs):
        raise RuntimeError("storage went away")

    monkeypatch.setattr(sweep_module, where, fail)
    with pytest.raises(RuntimeError, match="storage went away"):
        run_sweep(work, sweep, f"raises_{where}")
    parent, _ = runs(work, f"raises_{where}")
    assert parent.info.status == "FAILED"


def test_summary_counts_no_surplus_trial_as_failed_and_logs_the_sweep_file_as_read_regression(work, capsys):
    """A worker that found the budget full recorded a failed trial, counted in "failed"; the sweep file was
    read again at the end, so an edited or moved file failed the summary or logged other settings."""
    path = smoke_sweep(work / "surplus.yaml", work / "data", n_trials=1)
    sweep = load_sweep(path)
    path.unlink()
    study = optuna.create_study()
    study.tell(study.ask(), 1.0)
    surplus = study.ask()
    surplus.set_user_attr("surplus", True)
    study.tell(surplus, state=TrialState.FAIL)
    client = mlflow.MlflowClient(tracking(work))
    parent = client.create_run(client.create_experiment("surplus")).info.run_id
    counts = summarize(study, sweep, client, parent)
    assert (counts["complete"], counts["fail"], counts["surplus"]) == (1, 0, 1)
    assert "1 complete, 0 pruned, 0 failed" in capsys.readouterr().err
    logged = mlflow.artifacts.download_artifacts(run_id=parent, artifact_path="sweep.yaml",
                                                 tracking_uri=tracking(work), dst_path=str(work / "dl"))
    assert Path(logged).read_text() == sweep.text and "n_trials: 1" in sweep.text


def test_resuming_with_a_different_sweep_is_refused(work, smoke, capsys):
    changed = smoke_sweep(work / "changed.yaml", work / "data",
                          space={"model.representation": {"choice": ["euler"]}})
    assert run_sweep(work, changed, "smoke") == 2
    assert "different sweep" in capsys.readouterr().err
    assert len(load(work, "smoke").trials) == 3


def test_a_fit_config_edited_between_runs_of_a_study_is_refused_regression(work):
    """Only the configs' paths were compared: a study resumed after an edit (lr 1e-4 → 1e-2) ranked both."""
    import shutil

    config = work / "smoke_edit.yaml"
    shutil.copy(REPO / "conf" / "smoke.yaml", config)
    sweep = yaml.safe_load(smoke_sweep(work / "edit.yaml", work / "data").read_text())
    sweep["fit"]["configs"] = [str(config)]
    (work / "edit.yaml").write_text(yaml.safe_dump(sweep, sort_keys=False))
    stored = load_sweep(work / "edit.yaml").identity()
    assert load_sweep(work / "edit.yaml").differences(stored) == []
    config.write_text(config.read_text() + "\n# a comment is an edit too: the file is compared byte for byte\n")
    assert load_sweep(work / "edit.yaml").differences(stored) == [f"{config} was edited since"]
    # a study created before the contents were recorded is compared as it was
    old = json.loads(stored)
    del old["config_sha256"]
    assert load_sweep(work / "edit.yaml").differences(json.dumps(old)) == []
    old["metric"] = "val/loss"
    assert load_sweep(work / "edit.yaml").differences(json.dumps(old)) == ["metric"]


def test_pruned_trial_is_recorded_as_pruned(work):
    # any rotation error is above 0°, so the first validation prunes
    sweep = smoke_sweep(work / "prune.yaml", work / "data", n_trials=1,
                        pruner={"type": "threshold", "upper": 0.0})
    assert run_sweep(work, sweep, "prune") == 0
    (trial,) = load(work, "prune").trials
    assert trial.state == TrialState.PRUNED
    assert trial.intermediate_values  # reported by the pruning callback before it pruned
    parent, (child,) = runs(work, "prune")
    assert child.info.status == "KILLED"
    assert child.data.tags["optuna.state"] == "PRUNED"
    # the pruner saw the objective's value of that validation, not another metric's
    (logged,) = mlflow.MlflowClient(tracking(work)).get_metric_history(child.info.run_id, "val/rotation_mae_deg")
    assert trial.intermediate_values == {0: pytest.approx(logged.value)}
    assert parent.data.metrics["trials_pruned"] == 1


def _wide_perturbations(work: Path) -> str:
    """Validation draws beyond the smoke expert's ±20°: refused when the fit sets up its data."""
    path = work / "wide_30deg.csv"
    write_perturbations(path, fixed_decalibrations(100, 30.0, 1.5, seed=0))
    return str(path)


def test_failed_trial_is_recorded_as_failed(work, capsys):
    # the grid runs the seed's own draws (also the preflight's point), then draws beyond the expert's range
    wide = _wide_perturbations(work)
    sweep = smoke_sweep(work / "fail.yaml", work / "data", n_trials=3, sampler={"type": "grid"},
                        pruner={"type": "none"}, space={"data.val_perturbations": {"choice": [None, wide]}})
    # regression: it exited 0, so `regnet sweep && ...` went on with a comparison short of a grid point
    assert run_sweep(work, sweep, "fail") == 1
    err = capsys.readouterr().err
    assert "1 trial(s) failed on errors of their own" in err
    assert f"trial 1 {{'data.val_perturbations': '{wide}'}}: DataError:" in err
    study = load(work, "fail")
    assert [t.state for t in study.trials] == [TrialState.COMPLETE, TrialState.FAIL, TrialState.COMPLETE]
    # regression: the failed point was drawn again and again (it had the fewest trials), so the rest of the grid
    # never ran; a trial that fails on an error of its own uses its point up
    assert [t.params["data.val_perturbations"] for t in study.trials] == [None, wide, None]
    assert "exceed the expert's range" in study.trials[1].user_attrs["error"]
    _, children = runs(work, "fail")
    failed = [c for c in children if c.data.tags["optuna.state"] == "FAIL"]
    assert len(failed) == 1 and failed[0].info.status == "FAILED"
    assert "exceed the expert's range" in failed[0].data.tags["error"]
    parent, _ = runs(work, "fail")
    assert parent.info.status == "FINISHED"  # the study ran to its end
    # a run that trains nothing more: the earlier failure is said, and does not fail this run
    assert run_sweep(work, sweep, "fail", "--n-trials", "2") == 0
    assert "1 trial(s) of earlier runs of the study failed on errors of their own" in capsys.readouterr().err


def test_a_study_whose_every_trial_failed_exits_1_regression(work, capsys, monkeypatch):
    """It exited 0, with "0 complete, 1 failed" on stderr."""
    def training_step(self, batch, batch_idx):
        raise RuntimeError("a trial that fails in training")

    monkeypatch.setattr(RegNet, "training_step", training_step)
    sweep = smoke_sweep(work / "allfail.yaml", work / "data", n_trials=1, pruner={"type": "none"})
    assert run_sweep(work, sweep, "allfail") == 1
    assert "0 complete, 0 pruned, 1 failed" in capsys.readouterr().err
    parent, _ = runs(work, "allfail")
    assert parent.info.status == "FAILED"


def test_a_tracking_store_lost_mid_sweep_stops_the_worker_regression(work, caplog, monkeypatch):
    """A tracking server that went away during a trial failed every trial after it too, each after MLflow's retries
    and with ~430 lines of traceback (688 lines and 2 minutes for 3 trials), until the worker's attempts were
    spent. The worker now stops after the trial it was in, whose point runs again on resume."""
    from mlflow.exceptions import MlflowException

    def training_step(self, batch, batch_idx):  # as an MLFlowLogger's call does when its server is gone
        raise MlflowException("API request to http://127.0.0.1:5124/api/2.0/mlflow/runs/log-batch failed with "
                              "exception HTTPConnectionPool(host='127.0.0.1', port=5124): Max retries exceeded")

    monkeypatch.setattr(RegNet, "training_step", training_step)
    sweep = smoke_sweep(work / "lost.yaml", work / "data", n_trials=3, pruner={"type": "none"})
    assert run_sweep(work, sweep, "lost") == 1
    study = load(work, "lost")
    assert [t.state for t in study.trials] == [TrialState.FAIL]  # not one failing trial per attempt left
    assert "error" not in study.trials[0].user_attrs  # a fault of the machine: its point is not used up
    assert "TrackingLost" in caplog.text and "this worker stops: run the same command again" in caplog.text


def test_preflight_sets_up_the_first_trials_data(work, capsys):
    """Its validation draws are read (and checked against the expert's range) before the study is created."""
    sweep = smoke_sweep(work / "wide.yaml", work / "data", n_trials=1, pruner={"type": "none"},
                        space={"data.val_perturbations": {"choice": [_wide_perturbations(work)]}})
    assert run_sweep(work, sweep, "wide") == 2
    assert "the fit config of the first trial is rejected: DataError: " in capsys.readouterr().err
    with pytest.raises(KeyError):
        load(work, "wide")


def test_preflight_tries_every_choice_and_range_end_regression(work, capsys):
    """Only the first point was checked: a typo in a later choice failed its trials one by one."""
    for space, message in [({"model.width": {"choice": [0.125, -1.0]}}, "space.model.width: the fit config with -1.0"),
                           ({"model.lr": {"log_uniform": [1e-4, 2.0]}}, None),
                           ({"model.representation": {"choice": ["euler", "quaternoin"]}},
                            "space.model.representation: the fit config with 'quaternoin' is rejected")]:
        sweep = smoke_sweep(work / "pre.yaml", work / "data", space=space)
        if message is None:  # a wide but valid range passes; nothing runs here
            from regnet_pl.sweep import preflight
            preflight(load_sweep(sweep), str(work / "pre.journal"))
            continue
        assert run_sweep(work, sweep, "pre") == 2
        assert message in capsys.readouterr().err
    with pytest.raises(KeyError):
        load(work, "pre")  # refused before the study was created


def test_grid_reruns_a_point_whose_trial_was_interrupted():
    # regression: Optuna's GridSampler counts a failed (e.g. interrupted) trial as visited, so a resumed
    # study never reran that point. An interrupted trial has no "error" attribute (Objective sets it on errors)
    study = optuna.create_study(sampler=CoverGridSampler({"x": ["a", "b", "c"]}))
    seen = []

    def objective(trial):
        x = trial.suggest_categorical("x", ["a", "b", "c"])
        seen.append(x)
        if len(seen) == 2:
            raise RuntimeError("interrupted")
        return 0.0

    study.optimize(objective, n_trials=4, catch=(RuntimeError,))
    assert seen == ["a", "b", "b", "c"]


def test_grid_gives_trials_started_together_different_points_regression():
    """Two workers released together both asked for a trial before either had written its point, and both
    took the first point (17 of 20 tries on one journal file), leaving another unvisited."""
    grid = {"x": ["a", "b", "c"], "y": [0, 1]}
    study = optuna.create_study(sampler=CoverGridSampler(grid))
    first, second = study.ask(), study.ask()  # neither has suggested yet
    points = [(t.suggest_categorical("x", grid["x"]), t.suggest_categorical("y", grid["y"]))
              for t in (second, first)]  # the later trial asks first
    assert points == [("a", 1), ("a", 0)]
    study.tell(first, 0.0)
    study.tell(second, 0.0)
    third = study.ask()
    assert (third.suggest_categorical("x", grid["x"]), third.suggest_categorical("y", grid["y"])) == ("b", 0)


def test_storage_spec(tmp_path):
    assert isinstance(open_storage(str(tmp_path / "x.journal")), optuna.storages.JournalStorage)
    for url in ("sqlite:x.db", "postgresql:/user@host/db"):  # regression: became journal files of that name
        with pytest.raises(ValueError, match="looks like a database URL without '://'"):
            open_storage(url)
    assert isinstance(open_storage(str(tmp_path / "study:v2.journal")), optuna.storages.JournalStorage)
    assert redact("postgresql://user:secret@127.0.0.1:5432/db") == "postgresql://user:***@127.0.0.1:5432/db"


def test_malformed_tracking_uri_is_refused_before_the_study_regression(work, capsys):
    """SQLAlchemy's ArgumentError came as a traceback, after the study was created in its storage."""
    sweep = smoke_sweep(work / "uri.yaml", work / "data")
    assert main(["--config", str(sweep), "--storage", str(work / "uri.journal"), "--study-name", "uri",
                 "--tracking-uri", "sqlite:/nowhere/mlflow.db"]) == 2
    assert "--tracking-uri sqlite:/nowhere/mlflow.db: cannot open the MLflow tracking store" in capsys.readouterr().err
    with pytest.raises(KeyError):
        load(work, "uri")


def test_a_study_name_with_a_quote_is_refused_before_the_study_regression(work, capsys):
    """It broke MLflow's filter string (a traceback) after the Optuna study was created."""
    sweep = smoke_sweep(work / "quote.yaml", work / "data")
    assert main(["--config", str(sweep), "--storage", str(work / "quote.journal"), "--study-name", "o'brien"]) == 2
    assert capsys.readouterr().err == ("regnet sweep: --study-name must be letters, digits, '_', '.', '-', got "
                                       "\"o'brien\"\n")
    assert not (work / "quote.journal").exists()


def test_sqlite_is_refused_for_several_workers(work, capsys):
    sweep = smoke_sweep(work / "sqlite.yaml", work / "data")
    assert main(["--config", str(sweep), "--storage", "sqlite:///optuna.db", "--workers", "2"]) == 2
    err = capsys.readouterr().err
    assert "SQLite is not safe" in err and "postgresql://" in err


def ddp_sweep(path: Path, data_root: Path, strategy: str, **changes) -> Path:
    """The smoke sweep with every trial on two CPU processes under ``strategy``."""
    smoke_sweep(path, data_root, **changes)
    sweep = yaml.safe_load(path.read_text())
    sweep["fit"]["overrides"].update({"trainer.accelerator": "cpu", "trainer.devices": 2,
                                      "trainer.strategy": strategy})
    path.write_text(yaml.safe_dump(sweep, sort_keys=False))
    return path


def test_ddp_trials_that_would_run_the_sweep_again_are_refused_regression(work, capsys):
    """strategy ddp (Lightning's choice for devices=auto on a multi-GPU machine) started `regnet sweep` again
    for rank 1, which ran trials of its own: 4 failed trials for n_trials 2, with tracebacks."""
    sweep = ddp_sweep(work / "ddp.yaml", work / "data", "ddp")
    assert run_sweep(work, sweep, "ddp") == 2
    err = capsys.readouterr().err
    assert "trials on 2 device(s) × 1 node(s): strategy DDPStrategy starts the command again" in err
    assert "trainer.devices: 1" in err and "ddp_spawn" in err
    with pytest.raises(KeyError):
        load(work, "ddp")  # refused before the study was created


def test_ddp_spawn_trials_need_an_rdb_storage(work, capsys):
    sweep = ddp_sweep(work / "spawn_journal.yaml", work / "data", "ddp_spawn")
    assert run_sweep(work, sweep, "spawn_journal") == 2
    assert "only through an RDB storage, not the journal file" in capsys.readouterr().err


@pytest.mark.slow  # two gloo processes per trial, like test_training_cli's DDP fit
def test_ddp_spawn_trials_take_the_value_of_their_checkpoint_regression(work):
    """Under ddp_spawn Lightning hands back the best checkpoint's path but not its score, so the trial's
    value was its last validation's while it named the best checkpoint."""
    sweep = ddp_sweep(work / "spawn.yaml", work / "data", "ddp_spawn", n_trials=1, pruner={"type": "none"})
    storage = f"sqlite:///{work / 'spawn.db'}"
    assert main(["--config", str(sweep), "--storage", storage, "--study-name", "spawn",
                 "--tracking-uri", tracking(work)]) == 0
    (trial,) = optuna.load_study(study_name="spawn", storage=storage).trials
    assert trial.state == TrialState.COMPLETE
    assert len(trial.intermediate_values) == 2  # the pruning callback reported both validations
    assert trial.value == min(trial.intermediate_values.values())
    assert trial.user_attrs["last_value"] == trial.intermediate_values[1]
    assert Path(trial.user_attrs["checkpoint"]).is_file()
    _, (child,) = runs(work, "spawn")
    assert child.info.status == "FINISHED" and "val/rotation_mae_deg" in child.data.metrics


@pytest.mark.slow  # two gloo processes per trial
def test_a_pruned_ddp_spawn_trial_is_recorded_as_pruned_regression(work):
    """Under ddp_spawn the pruning callback only stops the ranks: the trial was recorded as complete with the
    value of the epoch it was stopped at, and could become the study's best."""
    sweep = ddp_sweep(work / "spawn_prune.yaml", work / "data", "ddp_spawn", n_trials=1,
                      pruner={"type": "threshold", "upper": 0.0})
    storage = f"sqlite:///{work / 'spawn_prune.db'}"
    assert main(["--config", str(sweep), "--storage", storage, "--study-name", "spawn_prune",
                 "--tracking-uri", tracking(work)]) == 0
    (trial,) = optuna.load_study(study_name="spawn_prune", storage=storage).trials
    assert trial.state == TrialState.PRUNED and list(trial.intermediate_values) == [0]
    _, (child,) = runs(work, "spawn_prune")
    assert child.info.status == "KILLED" and child.data.tags["optuna.state"] == "PRUNED"


def test_gpu_shares():
    assert gpu_shares([], 3) == [None, None, None]
    assert gpu_shares(["0", "1", "2", "3"], 2) == ["0,1", "2,3"]
    assert gpu_shares(["0", "1", "2"], 2) == ["0", "1"]  # equal shares: the third GPU stays idle
    assert gpu_shares(["4", "6"], 3) == ["4", "6", "4"]
    assert gpu_shares(["GPU-a"], 1) == ["GPU-a"]


def test_workers_get_their_share_of_the_gpus(monkeypatch, capsys):
    started = []

    urls = {"storage": "postgresql://u:pw@db/optuna", "tracking_uri": "http://u:pw@mlflow:5000"}

    class Popen:
        def __init__(self, cmd, env):
            started.append((cmd[cmd.index("--worker-index") + 1], env.get("CUDA_VISIBLE_DEVICES")))
            # regression: the URLs were on the workers' command lines, which `ps` shows every user
            assert not any("pw" in a for a in cmd)
            assert env["REGNET_SWEEP_STORAGE"] == urls["storage"]
            assert env["REGNET_SWEEP_TRACKING_URI"] == urls["tracking_uri"]

        def wait(self):
            return 0

    monkeypatch.setattr(sweep_module.subprocess, "Popen", Popen)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2,3,5,7")
    assert sweep_module._spawn(["--config", "x.yaml"], 2, "parent", urls) == 0
    assert started == [("0", "2,3"), ("1", "5,7")]
    assert "worker 1 on GPU 5,7" in capsys.readouterr().err
    started.clear()
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    monkeypatch.setattr(sweep_module.torch.cuda, "device_count", lambda: 0)
    assert sweep_module._spawn(["--config", "x.yaml"], 2, "parent", urls) == 0
    assert started == [("0", None), ("1", None)]  # no GPU: the workers inherit the environment


def _malformed(raw: dict, key: str, value) -> dict:
    raw = yaml.safe_load(yaml.safe_dump(raw))
    node = raw
    *parents, leaf = key
    for p in parents:
        node = node[p]
    if value is None:
        del node[leaf]
    else:
        node[leaf] = value
    return raw


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        (("space", "model.bogus"), {"choice": [1]}, "space.model.bogus: unknown parameter"),
        (("space", "bogus"), {"choice": [1]}, "space.bogus: unknown parameter"),
        (("space", "model.representation"), {"choice": []}, "model.representation.choice: empty choice"),
        # regression: a single value not in a list was called an empty choice list
        (("space", "model.representation"), {"choice": "quaternion"},
         "model.representation.choice: must be a list of values, got 'quaternion' (one value: ['quaternion'])"),
        (("space", "model.lr"), {"log_uniform": [1e-3, 1e-4]}, "model.lr.log_uniform: low must be < high"),
        (("space", "model.lr"), {"uniform": [1e-3, 1e-3]}, "model.lr.uniform: low must be < high"),
        (("space", "model.lr"), {"log_uniform": [0.0, 1e-3]}, "model.lr.log_uniform: log_uniform needs low > 0"),
        (("space", "model.lr"), {"normal": [0, 1]}, "space.model.lr: must be a mapping with exactly one of"),
        (("space", "range"), {"choice": [[20, -1.5]]}, "space.range.choice[0]"),
        (("objective", "direction"), "minimise", "objective.direction: must be minimize or maximize"),
        (("objective", "metric"), "val/rotation", "objective.metric: unknown metric"),
        (("pruner",), {"type": "median-ish"}, "pruner.type: unknown pruner 'median-ish'"),
        (("pruner", "warmup"), 3, "pruner.warmup: unknown argument of MedianPruner"),
        (("sampler",), {"type": "grid"}, "space.model.f: the grid sampler needs choice parameters only"),
        (("n_trials",), 0, "n_trials: must be an integer >= 1"),
        (("trials",), 3, "trials: unknown key"),
        (("fit", "overrides", "trainer.logger"), False, "fit.overrides.trainer.logger: is set by the sweep"),
        (("fit", "overrides", "model.max_rotation_deg"), 5, "space.range: sets model.max_rotation_deg"),
        (("fit", "configs"), ["conf/missing.yaml"], "fit.configs[0]: conf/missing.yaml not found"),
        (("name",), None, "name: missing"),
        # regression: the trial's value was its worst validation's
        (("fit", "overrides", "checkpoint.mode"), "max", "fit.overrides.checkpoint.mode: 'max' ranks "
                                                         "val/rotation_mae_deg against the objective's direction"),
    ],
)
def test_malformed_sweep_file_names_file_and_key(tmp_path, key, value, message):
    raw = yaml.safe_load(smoke_sweep(tmp_path / "ok.yaml", tmp_path).read_text())
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_malformed(raw, key, value)))
    with pytest.raises(ValueError) as err:
        load_sweep(bad)
    assert str(err.value).startswith(f"{bad}: ")
    assert message in str(err.value)


def test_a_checkpoint_monitor_override_is_ranked_in_the_objectives_direction_regression(tmp_path):
    # it kept checkpoint.mode's default min, so under maximize the trial's value was its worst validation's
    path = smoke_sweep(tmp_path / "max.yaml", tmp_path, objective={"metric": "val/loss", "direction": "maximize"})
    raw = yaml.safe_load(path.read_text())
    raw["fit"]["overrides"]["checkpoint.monitor"] = "val/loss"
    path.write_text(yaml.safe_dump(raw))
    args = sweep_module.fit_args(load_sweep(path), {}, tmp_path, False)
    assert "--checkpoint.mode=max" in args and args.count("--checkpoint.monitor=val/loss") == 1


def test_malformed_sweep_file_fails_the_command(tmp_path, capsys):
    raw = yaml.safe_load(smoke_sweep(tmp_path / "ok.yaml", tmp_path).read_text())
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_malformed(raw, ("objective", "direction"), "up")))
    assert main(["--config", str(bad)]) == 2
    assert f"{bad}: objective.direction" in capsys.readouterr().err


def test_shipped_sweeps_are_valid(monkeypatch):
    monkeypatch.chdir(REPO)  # their fit configs are relative to the repository root
    names = {load_sweep(p.relative_to(REPO)).name for p in sorted((REPO / "sweeps").glob("*.yaml"))}
    assert {"representations", "ranges", "smoke"} <= names


@pytest.mark.slow
def test_two_workers_share_a_journal_study(work):
    sweep = smoke_sweep(work / "journal.yaml", work / "data", n_trials=4, pruner={"type": "none"})
    assert run_sweep(work, sweep, "journal", "--workers", "2") == 0
    finished = [t for t in load(work, "journal").trials if t.state == TrialState.COMPLETE]
    assert len(finished) == 4
    assert len({t.user_attrs["worker"] for t in finished}) == 2
    _, children = runs(work, "journal")
    assert len(children) == 4


def test_a_swept_seed_is_the_trials_seed_everything_param(work):
    """The sweep logs seed_everything, and so does every fit: one value, or MLflow refuses the second."""
    sweep = smoke_sweep(work / "seed.yaml", work / "data", n_trials=1, space={"seed_everything": {"choice": [3]}})
    assert run_sweep(work, sweep, "seed") == 0
    _, (child,) = runs(work, "seed")
    assert child.info.status == "FINISHED" and child.data.params["seed_everything"] == "3"


def test_importances_leave_out_a_parameter_every_trial_shares_regression():
    """`make sweep --n-trials 2` gave seed_everything 0.11 importance, though both trials had seed 0."""
    from optuna.distributions import CategoricalDistribution, FloatDistribution
    from optuna.trial import create_trial

    from regnet_pl.sweep import varied_params

    dists = {"seed": CategoricalDistribution([0, 1]), "lr": FloatDistribution(1e-5, 1e-3, log=True)}
    trials = [create_trial(params={"seed": 0, "lr": lr}, distributions=dists, value=v)
              for lr, v in ((1e-4, 1.0), (3e-4, 0.5))]
    assert varied_params(trials) == ["lr"]
    assert varied_params(trials[:1]) == []
