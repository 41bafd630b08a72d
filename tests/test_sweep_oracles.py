"""`regnet sweep` oracles that mutation testing showed missing: the distributions each space kind hands Optuna, the
best trial the parent run names in either direction, the study's direction, the perturbation files a range trial
drops, and the defaults of a sweep file's objective; then (a second round) each sweep-file check and its key, a
resumed study's differences, worker seeds and GPU shares, the spawned workers' exit codes, threads and Ctrl-C,
dead workers' trials and runs, the summary and the failed-trial report, the DDP checks, storage and study keys,
the parent run among twins, a trial's fit arguments, and main()'s argument checks and exit codes."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import mlflow
import numpy as np
import optuna
import pytest
import yaml
from lightning.pytorch.strategies.launchers import _MultiProcessingLauncher
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution
from optuna.trial import TrialState, create_trial

from regnet_pl import sweep as sweep_module
from regnet_pl.sweep import FIG4_METRIC, load_sweep, open_storage, summarize

REPO = Path(__file__).resolve().parents[1]
SMOKE_CONFIG = str(REPO / "conf" / "smoke.yaml")

def _sweep(tmp_path: Path, space: dict, **changes) -> Path:
    """A sweep of conf/smoke.yaml (absolute path) with ``space`` and top-level ``changes``."""
    raw = {"name": "oracle", "fit": {"configs": [str(REPO / "conf" / "smoke.yaml")], "overrides": {}},
           "n_trials": 1, "space": space, **changes}
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def test_each_space_kind_hands_optuna_its_own_distribution_and_bounds(tmp_path):
    """uniform / log_uniform / int / choice / range become Optuna distributions with the file's bounds (a log
    scale only for log_uniform, both ends of an int included) and the range's labels, as the trial records them."""
    sweep = load_sweep(_sweep(tmp_path, {
        "model.f": {"uniform": [10.0, 1000.0]},
        "model.lr": {"log_uniform": [1.0e-5, 1.0e-3]},
        "data.batch_size": {"int": [2, 5]},
        "model.representation": {"choice": ["euler", "quaternion"]},
        "range": {"choice": [[20, 1.5], [2.5, 0.25]]},
    }))
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    drawn = []
    for _ in range(40):
        trial = study.ask()
        drawn.append({name: p.suggest(trial) for name, p in sweep.space.items()})
        study.tell(trial, 0.0)
    assert study.trials[0].distributions == {
        "model.f": FloatDistribution(10.0, 1000.0),
        "model.lr": FloatDistribution(1.0e-5, 1.0e-3, log=True),
        "data.batch_size": IntDistribution(2, 5),
        "model.representation": CategoricalDistribution(["euler", "quaternion"]),
        "range": CategoricalDistribution(["20deg/1.5m", "2.5deg/0.25m"]),
    }
    assert {d["data.batch_size"] for d in drawn} == {2, 3, 4, 5}
    assert {d["range"] for d in drawn} == {"20deg/1.5m", "2.5deg/0.25m"}
    assert sweep.space["range"].fit_values("2.5deg/0.25m") == {"model.max_rotation_deg": 2.5,
                                                              "model.max_translation_m": 0.25}


@pytest.mark.parametrize(("direction", "best"), [("minimize", 1), ("maximize", 2)])
def test_the_parent_run_names_the_best_trial_of_the_objectives_direction(tmp_path, direction, best):
    """best/<metric>, best_trial, best_run_id and best_checkpoint are those of the trial with the lowest (minimize)
    or highest (maximize) value, not the last, the first or a pruned one's last report."""
    sweep = load_sweep(_sweep(tmp_path, {"model.width": {"choice": [0.125]}},
                              objective={"metric": FIG4_METRIC, "direction": direction}))
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.create_experiment("oracle")
    parent = client.create_run(experiment).info.run_id
    dist = {"model.width": CategoricalDistribution([0.125])}
    study = optuna.create_study(direction=direction)
    runs = []
    for number, (value, state) in enumerate([(3.0, TrialState.COMPLETE), (0.5, TrialState.COMPLETE),
                                             (9.0, TrialState.COMPLETE), (0.1, TrialState.PRUNED),
                                             (2.0, TrialState.COMPLETE)]):
        run_id = client.create_run(experiment).info.run_id
        runs.append(run_id)
        attrs = {"mlflow_run_id": run_id, "checkpoint": f"trial-{number:03d}/best.ckpt", "last_value": value + 1}
        study.add_trial(create_trial(params={"model.width": 0.125}, distributions=dist, state=state, user_attrs=attrs,
                                     value=value if state == TrialState.COMPLETE else None,
                                     intermediate_values={0: value}))
    counts = summarize(study, sweep, client, parent)
    assert (counts["complete"], counts["pruned"]) == (4, 1)
    data = client.get_run(parent).data
    assert data.metrics[f"best/{FIG4_METRIC}"] == {1: 0.5, 2: 9.0}[best]
    assert data.tags["best_trial"] == str(best)
    assert data.tags["best_run_id"] == runs[best]
    assert data.tags["best_checkpoint"] == f"trial-{best:03d}/best.ckpt"
    assert (data.metrics["trials_complete"], data.metrics["trials_pruned"], data.metrics["trials_fail"]) == (4, 1, 0)


@pytest.mark.parametrize("direction", ["minimize", "maximize"])
def test_a_new_study_is_created_in_the_sweeps_direction(tmp_path, direction):
    study, _ = sweep_module.open_study(open_storage(str(tmp_path / "d.journal")), "d", direction)
    assert study.direction.name.lower() == direction


def test_the_objective_defaults_to_minimizing_the_rotation_mae(tmp_path):
    sweep = load_sweep(_sweep(tmp_path, {"model.width": {"choice": [0.125]}}))
    assert (sweep.metric, sweep.direction) == ("val/rotation_mae_deg", "minimize")
    args = sweep_module.fit_args(sweep, {}, tmp_path, False)
    assert "--checkpoint.monitor=val/rotation_mae_deg" in args and "--checkpoint.mode=min" in args


def test_a_swept_range_drops_the_configs_perturbation_files(tmp_path):
    """A perturbation CSV holds draws of one range: a trial of another range validates on draws of its own."""
    space = {"range": {"choice": [[20, 1.5], [10, 1.0]]}}
    sweep = load_sweep(_sweep(tmp_path, space))
    values = sweep.space["range"].fit_values("10deg/1m")
    args = sweep_module.fit_args(sweep, values, tmp_path, False)
    assert args.index("--data.val_perturbations=null") < args.index("--model.max_rotation_deg=10.0")
    assert "--data.test_perturbations=null" in args and "--model.max_translation_m=1.0" in args
    # no range swept: the configs' files stay
    plain = load_sweep(_sweep(tmp_path, {"model.width": {"choice": [0.125]}}))
    assert not any("perturbations" in a for a in sweep_module.fit_args(plain, {"model.width": 0.125}, tmp_path, False))
    # an override's file: test_an_overridden_perturbation_file_still_drops_the_configs_other_one_regression


# ---------------------------------------------------------------------- second round

WIDTH = {"model.width": {"choice": [0.125, 0.25]}}


def _raw(**changes) -> dict:
    """A valid sweep file's mapping (conf/smoke.yaml by absolute path) with top-level ``changes``."""
    return {"name": "oracle", "fit": {"configs": [SMOKE_CONFIG], "overrides": {}}, "n_trials": 1,
            "space": dict(WIDTH), **changes}


def _write(tmp_path: Path, raw: object, name: str = "sweep.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def client(tmp_path_factory) -> mlflow.MlflowClient:
    """One MLflow store for the module: a new SQLite store takes seconds to migrate."""
    return mlflow.MlflowClient(f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}")


@pytest.fixture
def sigterm():
    """main() installs its SIGTERM handler in this process: put the test runner's back."""
    previous = signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGTERM, previous)


# ------------------------------------------------------------------------------------------ load_sweep


def test_a_missing_sweep_file_is_a_file_not_found_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=f"sweep file not found: {tmp_path / 'none.yaml'}"):
        load_sweep(tmp_path / "none.yaml")


def test_a_sweep_file_that_is_not_a_mapping_is_refused(tmp_path):
    path = _write(tmp_path, ["name", "fit"])
    with pytest.raises(ValueError, match=f"^{path}: a sweep file is a mapping with keys name, storage, fit,"):
        load_sweep(path)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"n_trials": None}, "n_trials: missing"),
        ({"n_trials": True}, "n_trials: must be an integer >= 1, got True"),  # a bool is no count
        ({"name": "ok'quote"}, "name: must be letters, digits, '_', '.', '-', got \"ok'quote\""),
        ({"fit": [SMOKE_CONFIG]}, "fit: must be a mapping with configs, overrides"),
        ({"fit": {"configs": [SMOKE_CONFIG], "overide": {}}}, "fit.overide: unknown key (known: configs, overrides)"),
        ({"fit": {"configs": []}}, "fit.configs: must be a non-empty list of fit config files, got []"),
        ({"space": {"checkpoint.save_top_k": {"choice": [1, 2]}}},
         "space.checkpoint.save_top_k: unknown parameter: use seed_everything or <section>.<argument> with section "
         "one of model, data, trainer"),
        ({"fit": {"configs": [SMOKE_CONFIG], "overrides": {"model.lr": 1e-4}},
          "space": {"model.lr": {"log_uniform": [1e-5, 1e-3]}}}, "space.model.lr: is also in fit.overrides"),
        ({"space": {"range": {"choice": [[20, 1.5]]}, "model.max_rotation_deg": {"choice": [5.0, 10.0]}}},
         "space.range: sets model.max_rotation_deg"),
        ({"space": {"range": {"choice": [[20]]}}},
         "space.range.choice[0]: must be [max_rotation_deg, max_translation_m], got [20]"),
        ({"timeout_s": 0}, "timeout_s: must be > 0 seconds or null, got 0"),
        ({"sampler": {"type": "grid", "seed": 1}}, "sampler: grid takes no arguments"),
        ({"sampler": {"type": "tpe", "sed": 1}}, "sampler.sed: unknown argument of TPESampler"),
        ({"space": {"data.batch_size": {"int": [True, 4]}}}, "space.data.batch_size.int: must be a finite integer, "
                                                             "got True"),
        ({"space": {"data.batch_size": {"int": [1.5, 4]}}}, "space.data.batch_size.int: must be a finite integer, "
                                                            "got 1.5"),
        ({"space": {"model.f": {"uniform": [10.0, float("inf")]}}}, "space.model.f.uniform: must be a finite "
                                                                     "number, got inf"),
    ],
)
def test_each_sweep_file_check_names_its_key(tmp_path, changes, message):
    raw = {k: v for k, v in _raw(**changes).items() if v is not None}
    path = _write(tmp_path, raw)
    with pytest.raises(ValueError) as err:
        load_sweep(path)
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value)


def test_a_checkpoint_mode_of_another_monitored_metric_is_not_the_objectives(tmp_path):
    """checkpoint.mode is checked against the direction only when the checkpoint ranks the objective's metric."""
    overrides = {"checkpoint.monitor": "val/loss", "checkpoint.mode": "max"}
    sweep = load_sweep(_write(tmp_path, _raw(fit={"configs": [SMOKE_CONFIG], "overrides": overrides})))
    assert sweep.direction == "minimize" and sweep.overrides == overrides
    # its checkpoint is the user's: the sweep adds neither a monitor nor a mode
    args = sweep_module.fit_args(sweep, {"model.width": 0.125}, tmp_path, False)
    assert [a for a in args if a.startswith("--checkpoint.mo")] == ["--checkpoint.monitor=val/loss",
                                                                    "--checkpoint.mode=max"]
    # without a mode of the user's, the checkpoint keeps its config's: the objective's direction ranks another metric
    monitor = {"checkpoint.monitor": "val/loss"}
    sweep = load_sweep(_write(tmp_path, _raw(fit={"configs": [SMOKE_CONFIG], "overrides": monitor})))
    args = sweep_module.fit_args(sweep, {"model.width": 0.125}, tmp_path, False)
    assert [a for a in args if a.startswith("--checkpoint.mo")] == ["--checkpoint.monitor=val/loss"]


# ------------------------------------------------------------------------------ identity / differences


def test_differences_name_every_changed_part_beside_an_edited_config(tmp_path):
    """An edited config is said as such only when nothing else changed; with another change, both keys are."""
    config = tmp_path / "fit.yaml"
    config.write_text(Path(SMOKE_CONFIG).read_text())
    raw = _raw(fit={"configs": [str(config)], "overrides": {"model.lr": 1e-4}})
    stored = load_sweep(_write(tmp_path, raw)).identity()
    assert load_sweep(_write(tmp_path, raw)).differences(stored) == []
    lr = _raw(fit={"configs": [str(config)], "overrides": {"model.lr": 1e-3}})
    assert load_sweep(_write(tmp_path, lr)).differences(stored) == ["overrides"]
    config.write_text(config.read_text() + "\n# edited\n")
    assert load_sweep(_write(tmp_path, raw)).differences(stored) == [f"{config} was edited since"]
    wider = {**raw, "space": {"model.width": {"choice": [0.125, 0.5]}}}
    assert load_sweep(_write(tmp_path, wider)).differences(stored) == ["config_sha256", "space"]
    minimize = json.loads(stored)
    assert minimize["direction"] == "minimize"
    maximize = {**raw, "objective": {"direction": "maximize"}}
    assert "direction" in load_sweep(_write(tmp_path, maximize)).differences(stored)


def test_the_parent_runs_sampler_tag_holds_the_seed_that_drew(tmp_path):
    sweep = load_sweep(_write(tmp_path, _raw(sampler={"type": "random", "seed": 2})))
    assert json.loads(sweep.describe()["sweep.sampler"]) == {"type": "random", "seed": 2}
    assert json.loads(sweep.describe(7)["sweep.sampler"]) == {"type": "random", "seed": 7}


def test_a_worker_seed_is_drawn_from_the_seed_its_index_and_the_trials_before_it(tmp_path):
    """SeedSequence([seed, index, earlier]) in that order, its first word: the seed a trial records."""
    sweep = load_sweep(_write(tmp_path, _raw()))
    for index, earlier in ((1, 3), (3, 1), (0, 5), (2, 0)):
        expected = int(np.random.SeedSequence([5, index, earlier]).generate_state(1, dtype=np.uint32)[0])
        assert sweep_module.worker_seed(sweep, 5, index, earlier) == expected
    assert sweep_module.worker_seed(sweep, 5, 1, 3) != sweep_module.worker_seed(sweep, 5, 3, 1)


# ------------------------------------------------------------------------------------------------ fit_args


def test_arg_passes_a_string_as_it_is_and_anything_else_as_json():
    assert sweep_module._arg("data.val_perturbations", None) == "--data.val_perturbations=null"
    assert sweep_module._arg("checkpoint.save_last", False) == "--checkpoint.save_last=false"
    assert sweep_module._arg("model.lr", 0.5) == "--model.lr=0.5"
    assert sweep_module._arg("data.crop", [370, 1224]) == "--data.crop=[370, 1224]"
    assert sweep_module._arg("trainer.logger", {"init_args": {"log_model": False, "run_id": None}}) == \
        '--trainer.logger={"init_args": {"log_model": false, "run_id": null}}'
    assert sweep_module._arg("model.representation", "null") == "--model.representation=null"


def test_a_trials_fit_args_put_the_configs_first_and_its_own_folders_last(tmp_path):
    """The configs come first so the overrides win over them; the trial's logger and folders are the sweep's."""
    overrides = {"trainer.max_epochs": 2}
    sweep = load_sweep(_write(tmp_path, _raw(fit={"configs": [SMOKE_CONFIG, SMOKE_CONFIG], "overrides": overrides})))
    trial_dir = tmp_path / "runs" / "trial-007"
    args = sweep_module.fit_args(sweep, {"model.width": 0.25}, trial_dir, False)
    assert args[:5] == ["--config", SMOKE_CONFIG, "--config", SMOKE_CONFIG, "--trainer.max_epochs=2"]
    assert args[5:9] == ["--model.width=0.25", "--trainer.logger=false", f"--trainer.default_root_dir={trial_dir}",
                         f"--checkpoint.dirpath={trial_dir / 'checkpoints'}"]


def test_one_swept_range_end_drops_the_configs_perturbation_files_too(tmp_path):
    """Sweeping max_rotation_deg alone changes the range as much as a swept range pair does."""
    sweep = load_sweep(_write(tmp_path, _raw(space={"model.max_rotation_deg": {"uniform": [5.0, 20.0]}})))
    args = sweep_module.fit_args(sweep, {"model.max_rotation_deg": 10.0}, tmp_path, False)
    assert "--data.val_perturbations=null" in args and "--data.test_perturbations=null" in args


@pytest.mark.parametrize("given, dropped", [("data.test_perturbations", "data.val_perturbations"),
                                            ("data.val_perturbations", "data.test_perturbations")])
def test_an_overridden_perturbation_file_still_drops_the_configs_other_one_regression(tmp_path, given, dropped):
    """Overriding data.test_perturbations kept the config's data.val_perturbations too: a file drawn for one range
    validated (and ranked) every swept range. The override is the user's; the other file is dropped."""
    fit = {"configs": [SMOKE_CONFIG], "overrides": {given: "t.csv"}}
    sweep = load_sweep(_write(tmp_path, _raw(fit=fit, space={"range": {"choice": [[20, 1.5], [10, 1.0]]}})))
    args = sweep_module.fit_args(sweep, sweep.space["range"].fit_values("10deg/1m"), tmp_path, False)
    assert f"--{given}=t.csv" in args and f"--{dropped}=null" in args and f"--{given}=null" not in args


# ------------------------------------------------------------------------------------ names and params


def test_a_run_name_of_exactly_the_limit_is_kept_whole():
    name = sweep_module.trial_run_name(0, {"model.p": "x" * 108})
    assert len(name) == 120 and name == "trial-000 p=" + "x" * 108


def test_a_tuple_value_is_named_like_a_list():
    assert sweep_module.trial_run_name(1, {"range": (20, 1.5)}) == "trial-001 range=20/1.5"


# ------------------------------------------------------------------------------------------ GPUs, spawn


def test_visible_gpus_read_cuda_visible_devices_without_blanks(monkeypatch):
    monkeypatch.setattr(sweep_module.torch.cuda, "device_count", lambda: 2)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", " 2, 3,")
    assert sweep_module._visible_gpus() == ["2", "3"]
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")  # every GPU hidden: none, not the machine's two
    assert sweep_module._visible_gpus() == []
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    assert sweep_module._visible_gpus() == ["0", "1"]


class _Worker:
    """A fake worker process: ``code`` its exit status; ``hang``: it outlives the 60 s after a Ctrl-C."""

    def __init__(self, cmd: list[str], env: dict[str, str], code: int = 0, interrupt: bool = False,
                 hang: bool = False) -> None:
        self.cmd, self.env, self.code, self.interrupt, self.hang = cmd, env, code, interrupt, hang
        self.terminated = False

    def wait(self, timeout: float | None = None) -> int:
        if timeout is None and self.interrupt:
            raise KeyboardInterrupt
        if timeout is not None and self.hang:
            raise subprocess.TimeoutExpired(self.cmd, timeout)
        return self.code

    def terminate(self) -> None:
        self.terminated = True


def _fake_popen(monkeypatch, **per_worker) -> list[_Worker]:
    started: list[_Worker] = []

    def popen(cmd, env):
        started.append(_Worker(cmd, env, **{k: v[len(started)] for k, v in per_worker.items()}))
        return started[-1]

    monkeypatch.setattr(sweep_module.subprocess, "Popen", popen)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    monkeypatch.setattr(sweep_module.torch.cuda, "device_count", lambda: 0)
    return started


def test_a_worker_killed_by_a_signal_fails_the_command(monkeypatch, capsys):
    """-9 (SIGKILL, the out-of-memory killer) is a failure as much as 1 is."""
    started = _fake_popen(monkeypatch, code=[0, -9])
    assert sweep_module._spawn(["--config", "x.yaml"], 2, "parent", {}) == 1
    assert "worker(s) [1] exited with [-9]" in capsys.readouterr().err
    # each worker runs one process of its own, not --workers of them again
    assert all(w.cmd[w.cmd.index("--workers") + 1] == "1" for w in started)


def test_workers_share_the_cores_unless_omp_num_threads_is_set(monkeypatch):
    monkeypatch.setattr(sweep_module.os, "cpu_count", lambda: 8)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    started = _fake_popen(monkeypatch, code=[0, 0])
    assert sweep_module._spawn([], 2, "parent", {}) == 0
    assert [w.env["OMP_NUM_THREADS"] for w in started] == ["4", "4"]
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    started = _fake_popen(monkeypatch, code=[0, 0])
    assert sweep_module._spawn([], 2, "parent", {}) == 0
    assert [w.env["OMP_NUM_THREADS"] for w in started] == ["3", "3"]


def test_a_ctrl_c_waits_for_the_workers_then_stops_those_that_hang(monkeypatch):
    started = _fake_popen(monkeypatch, interrupt=[True, False], hang=[False, True])
    with pytest.raises(KeyboardInterrupt):
        sweep_module._spawn([], 2, "parent", {})
    assert [w.terminated for w in started] == [False, True]


# -------------------------------------------------------------------------------------- dead workers


def _exited_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_worker_attribute_without_a_pid_or_of_another_users_process_is_not_exited(monkeypatch):
    host = socket.gethostname()
    assert sweep_module._worker_exited(f"{host}:12ab") is False
    assert sweep_module._worker_exited(f"{host}:{_exited_pid()}") is True

    def kill(pid: int, sig: int) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(sweep_module.os, "kill", kill)
    assert sweep_module._worker_exited(f"{host}:1") is False


def _running_trial(study: optuna.Study, worker: str, run_id: str | None = None) -> None:
    trial = study.ask()
    trial.set_user_attr("worker", worker)
    if run_id is not None:
        trial.set_user_attr("mlflow_run_id", run_id)


def test_a_dead_workers_trial_ends_its_mlflow_run_as_failed(client):
    experiment = sweep_module.experiment_id(client, "dead-workers")
    run_id = client.create_run(experiment).info.run_id
    worker = f"{socket.gethostname()}:{_exited_pid()}"
    study = optuna.create_study()
    _running_trial(study, worker, run_id)
    assert sweep_module.fail_dead_trials(study, study._storage, client) == [0]
    run = client.get_run(run_id)
    assert run.info.status == "FAILED"
    assert run.data.tags["optuna.state"] == "FAIL"
    assert run.data.tags["error"] == f"worker {worker} exited during the trial"


def test_a_trial_that_ended_meanwhile_is_left_as_it_is(client):
    """Its worker recorded the end between the listing and the update: not dead, its run not failed."""
    experiment = sweep_module.experiment_id(client, "dead-workers")
    run_id = client.create_run(experiment).info.run_id
    study = optuna.create_study()
    _running_trial(study, f"{socket.gethostname()}:{_exited_pid()}", run_id)

    class Finished:
        def set_trial_state_values(self, trial_id, state, values=None):
            raise optuna.exceptions.UpdateFinishedTrialError("finished")

    assert sweep_module.fail_dead_trials(study, Finished(), client) == []
    run = client.get_run(run_id)
    assert run.info.status == "RUNNING" and "optuna.state" not in run.data.tags


def test_failing_a_run_that_another_store_holds_is_left_to_it(client):
    """A run id this MLflow store does not know (each machine may log to its own) raises nothing."""
    study = optuna.create_study()
    _running_trial(study, "elsewhere:1", "0123456789abcdef0123456789abcdef")
    _running_trial(study, "elsewhere:2")  # no run yet
    for trial in study.trials:
        sweep_module._fail_run(client, trial, "gone")


# ------------------------------------------------------------------------------------- failed trials


def _failed(study: optuna.Study, error: str | None) -> None:
    trial = study.ask()
    trial.suggest_categorical("x", ["a", "b"])
    if error is not None:
        trial.set_user_attr(sweep_module.ERROR_ATTR, error)
    study.tell(trial, state=TrialState.FAIL)


def test_failed_on_errors_names_this_runs_own_errors_and_counts_earlier_ones(capsys):
    study = optuna.create_study()
    _failed(study, "ValueError: earlier")  # 0: an earlier run's
    _failed(study, None)  # 1: interrupted, its point runs again
    _failed(study, "ValueError: diverged")  # 2: this run's
    _failed(study, None)  # 3: interrupted
    study.tell(study.ask(), 1.0)
    new = sweep_module.failed_on_errors(study, {0, 1})
    assert [t.number for t in new] == [2]
    err = capsys.readouterr().err
    assert "sweep: 1 trial(s) failed on errors of their own" in err
    assert f"  trial 2 {study.trials[2].params}: ValueError: diverged\n" in err
    assert "sweep: 1 trial(s) of earlier runs of the study failed on errors of their own (not run again)" in err
    assert "trial 0 " not in err and "trial 3 " not in err


def test_failed_on_errors_says_nothing_of_earlier_runs_without_their_errors(capsys):
    study = optuna.create_study()
    _failed(study, "ValueError: diverged")
    assert [t.number for t in sweep_module.failed_on_errors(study, set())] == [0]
    assert "earlier runs" not in capsys.readouterr().err
    assert sweep_module.failed_on_errors(optuna.create_study()) == []
    assert capsys.readouterr().err == ""


# ------------------------------------------------------------------------------------------- summarize


def test_a_summary_says_a_running_trial_and_that_nothing_was_skipped(tmp_path, client, capsys):
    sweep = load_sweep(_write(tmp_path, _raw()))
    parent = client.create_run(sweep_module.experiment_id(client, "summary")).info.run_id
    dist = {"model.width": CategoricalDistribution([0.125, 0.25])}
    study = optuna.create_study()
    for width, value in ((0.125, 2.0), (0.25, 1.0)):
        study.add_trial(create_trial(params={"model.width": width}, distributions=dist, value=value))
    study.ask()  # a live worker's
    counts = summarize(study, sweep, client, parent)
    assert (counts["complete"], counts["running"]) == (2, 1)
    err = capsys.readouterr().err
    assert "2 complete, 0 pruned, 0 failed, 1 running (a live worker's" in err
    assert client.get_run(parent).data.tags["artifacts.skipped"] == "none"


def test_a_summary_without_a_complete_trial_names_no_best(tmp_path, client, capsys):
    sweep = load_sweep(_write(tmp_path, _raw()))
    parent = client.create_run(sweep_module.experiment_id(client, "summary")).info.run_id
    study = optuna.create_study()
    _failed(study, "ValueError: diverged")
    assert summarize(study, sweep, client, parent)["fail"] == 1
    data = client.get_run(parent).data
    assert "best_trial" not in data.tags and not any(k.startswith("best/") for k in data.metrics)
    assert "best trial" not in capsys.readouterr().err


# ---------------------------------------------------------------------------------- check_distributed


def _trainer(devices: int, nodes: int, spawns: bool) -> SimpleNamespace:
    launcher = _MultiProcessingLauncher.__new__(_MultiProcessingLauncher) if spawns else None
    return SimpleNamespace(world_size=devices * nodes, num_devices=devices, num_nodes=nodes,
                           strategy=SimpleNamespace(launcher=launcher))


def test_check_distributed_lets_one_device_and_ddp_spawn_through_an_rdb_run(tmp_path):
    sweep = load_sweep(_write(tmp_path, _raw()))
    sweep_module.check_distributed(sweep, _trainer(1, 1, spawns=False), "optuna.journal")
    sweep_module.check_distributed(sweep, _trainer(2, 1, spawns=True), "sqlite:///optuna.db")
    with pytest.raises(ValueError, match=r"trials on 2 device\(s\) × 2 node\(s\): a sweep runs its trials in its "
                                         r"own process"):
        sweep_module.check_distributed(sweep, _trainer(2, 2, spawns=True), "postgresql://db/optuna")
    with pytest.raises(ValueError, match="only through an RDB storage, not the journal file optuna.journal"):
        sweep_module.check_distributed(sweep, _trainer(2, 1, spawns=True), "optuna.journal")


# --------------------------------------------------------------------------------------- storage, study


@pytest.mark.parametrize("spec", ["mysql:/host/db", "mariadb+pymysql:/host/db", "mssql:x", "oracle:x",
                                  "postgres:/host/db", "sqlite+pysqlite:x.db"])
def test_every_database_scheme_without_slashes_is_refused(tmp_path, spec, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="looks like a database URL without '://'"):
        open_storage(spec)
    assert list(tmp_path.iterdir()) == []  # no journal file of that name


def test_an_sqlite_storage_for_one_worker_fails_stale_trials_after_three_minutes(tmp_path):
    """The summary tells the user to rerun once "the heartbeat's 3 minutes are up"."""
    storage = open_storage(f"sqlite:///{tmp_path / 'optuna.db'}", workers=1)
    assert isinstance(storage, optuna.storages.RDBStorage)
    assert (storage.heartbeat_interval, storage.grace_period) == (60, 180)


def test_a_database_that_cannot_be_opened_is_said_without_its_password():
    with pytest.raises(ValueError) as err:
        open_storage("postgresql+psycopg://user:secret@127.0.0.1:1/db")
    assert str(err.value).startswith("--storage postgresql+psycopg://user:***@127.0.0.1:1/db: cannot open the "
                                     "database (")
    assert "secret" not in str(err.value)


def test_a_new_study_or_one_with_trials_gets_its_key_without_waiting(tmp_path, monkeypatch):
    """Only a keyless study without trials (just created by another process) is waited for."""
    def sleep(seconds: float) -> None:
        raise AssertionError("waited for a study key")

    monkeypatch.setattr(sweep_module.time, "sleep", sleep)
    storage = open_storage(str(tmp_path / "s.journal"))
    study, key = sweep_module.open_study(storage, "new", "minimize")
    assert study.user_attrs[sweep_module.STUDY_KEY] == key and len(key) == 32
    old = optuna.create_study(study_name="old", storage=storage)  # an earlier regnet-pl's: no key
    old.ask()
    study, key = sweep_module.open_study(storage, "old", "minimize")
    assert optuna.load_study(study_name="old", storage=storage).user_attrs[sweep_module.STUDY_KEY] == key


def _tags(study: str, key: str) -> dict[str, str]:
    return {"regnet.study": study, "regnet.study_key": key, "regnet.role": "study"}


def test_the_parent_run_is_the_oldest_of_twins(client):
    experiment = sweep_module.experiment_id(client, "twins")
    newer = client.create_run(experiment, start_time=2_000_000, tags=_tags("twins", "k1")).info.run_id
    older = client.create_run(experiment, start_time=1_000_000, tags=_tags("twins", "k1")).info.run_id
    assert newer != older and sweep_module.parent_run(client, experiment, "twins", "k1") == older


def test_a_parent_run_created_beside_a_twin_removes_itself(client, monkeypatch):
    """Two workers that both found no parent run created one each: the later one deletes its own."""
    experiment = sweep_module.experiment_id(client, "race")
    twin = client.create_run(experiment, start_time=1_000_000, tags=_tags("race", "k")).info.run_id
    search = client.search_runs
    calls = []

    def search_runs(*args, **kwargs):
        calls.append(args)
        return [] if len(calls) == 1 else search(*args, **kwargs)  # the twin was not there yet

    monkeypatch.setattr(client, "search_runs", search_runs)
    assert sweep_module.parent_run(client, experiment, "race", "k") == twin
    (mine,) = [r for r in client.search_runs([experiment], run_view_type=mlflow.entities.ViewType.DELETED_ONLY)]
    assert mine.data.tags["regnet.study_key"] == "k" and mine.info.run_id != twin


# ------------------------------------------------------------------------------------------------ main


@pytest.mark.parametrize(("flag", "value", "message"), [
    ("--workers", "0", "--workers must be >= 1, got 0"),
    ("--n-trials", "0", "--n-trials must be >= 1, got 0"),
    ("--seed", "-1", "--seed must be in [0, 2**32), got -1"),
    ("--seed", str(2**32), f"--seed must be in [0, 2**32), got {2**32}"),
])
def test_main_refuses_out_of_range_counts_and_seeds(tmp_path, capsys, monkeypatch, flag, value, message):
    monkeypatch.chdir(tmp_path)
    path = _write(tmp_path, _raw())
    assert sweep_module.main(["--config", str(path), flag, value]) == 2
    assert capsys.readouterr().err == f"regnet sweep: {message}\n"
    assert list(tmp_path.iterdir()) == [path]  # no storage opened


def test_a_spawned_worker_takes_its_urls_from_the_environment(tmp_path, monkeypatch, sigterm):
    monkeypatch.chdir(tmp_path)
    path = _write(tmp_path, _raw(storage=str(tmp_path / "file.journal")))
    monkeypatch.setenv("REGNET_SWEEP_STORAGE", str(tmp_path / "env.journal"))
    monkeypatch.setenv("REGNET_SWEEP_TRACKING_URI", "sqlite:///env-mlflow.db")
    calls = []
    monkeypatch.setattr(sweep_module, "run_worker", lambda *args: calls.append(args))
    assert sweep_module.main(["--config", str(path), "--parent-run-id", "p", "--worker-index", "3",
                              "--n-trials", "5", "--study-name", "s2", "--seed", "9"]) == 0
    (sweep, storage, study_name, n_trials, tracking_uri, parent_id, seed, index), = calls
    assert (storage, study_name, n_trials, tracking_uri, parent_id, seed, index) == (
        str(tmp_path / "env.journal"), "s2", 5, "sqlite:///env-mlflow.db", "p", 9, 3)
    assert sweep.path == str(path)


def test_an_interrupted_spawned_worker_exits_130(tmp_path, monkeypatch, sigterm):
    monkeypatch.chdir(tmp_path)
    path = _write(tmp_path, _raw(storage=str(tmp_path / "w.journal")))

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep_module, "run_worker", interrupted)
    assert sweep_module.main(["--config", str(path), "--parent-run-id", "p"]) == 130


def _main_with_workers(tmp_path: Path, client: mlflow.MlflowClient, monkeypatch, study_name: str, trials: list,
                       code: int = 0, extra: tuple[str, ...] = (), **changes) -> tuple[int, list]:
    """main() with --workers 2 whose workers add ``trials`` to the study and exit ``code``; the preflight (a
    fit's construction, checked elsewhere) is left out."""
    monkeypatch.chdir(tmp_path)
    path = _write(tmp_path, _raw(**changes), f"{study_name}.yaml")
    storage = str(tmp_path / f"{study_name}.journal")
    spawned = []

    def spawn(argv, workers, parent_id, secrets):
        spawned.append((argv, workers, secrets))
        study = optuna.load_study(study_name=study_name, storage=open_storage(storage))
        for trial in trials:
            study.add_trial(trial)
        return code

    monkeypatch.setattr(sweep_module, "preflight", lambda sweep, storage: None)
    monkeypatch.setattr(sweep_module, "_spawn", spawn)
    uri = client.tracking_uri
    rc = sweep_module.main(["--config", str(path), "--storage", storage, "--study-name", study_name,
                            "--tracking-uri", uri, "--workers", "2", *extra])
    return rc, spawned


def _trial(state: TrialState, width: float, value: float | None = None, error: str | None = None):
    return create_trial(params={"model.width": width}, distributions={"model.width": CategoricalDistribution(
        [0.125, 0.25])}, state=state, value=value, user_attrs={} if error is None else {"error": error},
        intermediate_values={0: 1.0} if state == TrialState.PRUNED else None)


def test_a_study_done_but_short_of_a_point_that_failed_on_its_own_exits_1(tmp_path, client, monkeypatch,
                                                                         sigterm):
    trials = [_trial(TrialState.COMPLETE, 0.125, 1.0), _trial(TrialState.FAIL, 0.25, error="ValueError: x")]
    rc, spawned = _main_with_workers(tmp_path, client, monkeypatch, "short", trials, 0,
                                     ("--n-trials", "2", "--seed", "7"))
    assert rc == 1
    ((argv, workers, secrets),) = spawned
    assert argv == ["--config", str(tmp_path / "short.yaml"), "--study-name", "short", "--n-trials", "2",
                    "--seed", "7"]
    assert workers == 2 and secrets == {"storage": str(tmp_path / "short.journal"),
                                        "tracking_uri": client.tracking_uri}


def test_a_study_of_pruned_and_interrupted_trials_exits_0(tmp_path, client, monkeypatch, sigterm):
    """Pruned trials were stopped on purpose and an interrupted one runs again on resume: no failure of the
    sweep's."""
    trials = [_trial(TrialState.PRUNED, 0.125), _trial(TrialState.FAIL, 0.25)]
    rc, _ = _main_with_workers(tmp_path, client, monkeypatch, "pruned", trials)
    assert rc == 0
    (parent,) = client.search_runs([client.get_experiment_by_name("pruned").experiment_id])
    assert parent.info.status == "FINISHED"


def test_a_failed_worker_fails_the_parent_run(tmp_path, client, monkeypatch, sigterm):
    rc, _ = _main_with_workers(tmp_path, client, monkeypatch, "crashed", [_trial(TrialState.COMPLETE, 0.125, 1.0)],
                               3)
    assert rc == 3
    (parent,) = client.search_runs([client.get_experiment_by_name("crashed").experiment_id])
    assert parent.info.status == "FAILED"


def test_a_study_of_the_other_direction_is_not_resumed(tmp_path, client, monkeypatch, capsys, sigterm):
    """A study made elsewhere (no sweep identity stored) in the other direction: its trials rank the other way."""
    optuna.create_study(study_name="updown", storage=open_storage(str(tmp_path / "updown.journal")),
                        direction="maximize").set_user_attr(sweep_module.STUDY_KEY, "made-elsewhere")
    rc, spawned = _main_with_workers(tmp_path, client, monkeypatch, "updown", [])
    assert rc == 2 and spawned == []
    assert "objective.direction: study 'updown' already exists with direction maximize" in capsys.readouterr().err


class _FitCli:
    """A built `regnet fit` stand-in: what preflight calls on it, recorded."""

    def __init__(self, args: list[str], calls: list) -> None:
        self.args, self.calls = args, calls
        self.trainer = _trainer(1, 1, spawns=False)
        self.datamodule = SimpleNamespace(entries={"train": ["d1"], "val": ["d2"], "test": ["d3"]},
                                          sources=lambda split: calls.append(("sources", split)))

    def before_fit(self) -> None:
        self.calls.append(("before_fit",))


def test_preflight_opens_the_first_points_train_and_val_drives_then_builds_every_other_value(tmp_path, monkeypatch):
    sweep = load_sweep(_write(tmp_path, _raw(space={"model.width": {"choice": [0.125, 0.25, 0.5]},
                                                    "data.batch_size": {"int": [2, 4]}})))
    calls: list = []
    monkeypatch.setattr(sweep_module, "_fit_cli", lambda args: calls.append(("build", args)) or _FitCli(args, calls))
    sweep_module.preflight(sweep, "optuna.journal")
    swept = ("--model.width", "--data.batch_size")
    built = [[a for a in c[1] if a.startswith(swept)] for c in calls if c[0] == "build"]
    assert built == [["--model.width=0.125", "--data.batch_size=2"], ["--model.width=0.25", "--data.batch_size=2"],
                     ["--model.width=0.5", "--data.batch_size=2"], ["--model.width=0.125", "--data.batch_size=4"]]
    assert [c for c in calls if c[0] != "build"] == [("before_fit",), ("sources", "train"), ("sources", "val")]


def test_a_study_refused_for_its_direction_keeps_no_identity_of_the_refused_sweep_regression(
        tmp_path, client, monkeypatch, capsys, sigterm):
    """A study without a stored sweep (made elsewhere, or by an earlier regnet-pl) refused for its direction was
    given the refused sweep's identity first, so the sweep of its own direction was then refused as "created from a
    different sweep (direction)" and the study could not be resumed at all."""
    storage = open_storage(str(tmp_path / "updown2.journal"))
    optuna.create_study(study_name="updown2", storage=storage, direction="maximize").set_user_attr(
        sweep_module.STUDY_KEY, "made-elsewhere")
    assert _main_with_workers(tmp_path, client, monkeypatch, "updown2", [])[0] == 2
    assert "regnet.sweep" not in optuna.load_study(study_name="updown2", storage=storage).user_attrs
    capsys.readouterr()
    rc, spawned = _main_with_workers(tmp_path, client, monkeypatch, "updown2", [], objective={"direction": "maximize"})
    assert "different sweep" not in capsys.readouterr().err
    assert rc == 0 and len(spawned) == 1
