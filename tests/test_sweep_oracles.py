"""`regnet sweep` oracles that mutation testing showed missing: the distributions each space kind hands Optuna, the
best trial the parent run names in either direction, the study's direction, the perturbation files a range trial
drops, and the defaults of a sweep file's objective."""

from __future__ import annotations

from pathlib import Path

import mlflow
import optuna
import pytest
import yaml
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution
from optuna.trial import TrialState, create_trial

from regnet_pl import sweep as sweep_module
from regnet_pl.sweep import FIG4_METRIC, load_sweep, open_storage, summarize

REPO = Path(__file__).resolve().parents[1]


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


def test_a_swept_range_drops_the_configs_perturbation_files_unless_an_override_names_one(tmp_path):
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
    # an override names one: the user's file, for every range
    named = load_sweep(_sweep(tmp_path, space, fit={"configs": [str(REPO / "conf" / "smoke.yaml")],
                                                     "overrides": {"data.val_perturbations": "v.csv"}}))
    args = sweep_module.fit_args(named, values, tmp_path, False)
    assert "--data.val_perturbations=v.csv" in args and not any(a.endswith("perturbations=null") for a in args)
