"""``regnet sweep``: an Optuna study over ``regnet fit`` configurations, tracked in MLflow.

A sweep file (``sweeps/*.yaml``, schema in ``sweeps/README.md``) names the study, the fit configs and
overrides every trial starts from, the search space (dotted fit keys such as ``model.lr`` plus ``range``,
the expert's (max_rotation_deg, max_translation_m) pair), the objective metric and direction, the trial
budget, the sampler and the pruner.

Each trial is a ``regnet fit`` in this process: the same LightningCLI (:class:`RegNetCLI`), configs and
defaults, with optuna-integration's Lightning pruning callback reporting the objective after every
validation epoch. Optuna's storage (a journal file by default, PostgreSQL for several machines) holds the
study, so a second invocation resumes it and any number of processes or machines can work on one study;
``n_trials`` counts the study's finished (complete + pruned) trials, whoever ran them.

MLflow (``--tracking-uri``, default the project's ``sqlite:///mlflow.db``): experiment = study name, one
parent run per study (found again on resume by its ``regnet.study`` and ``regnet.study_key`` tags, the key
being the study's own random id) and one child run per trial
(``mlflow.parentRunId``) holding the fit's own params and metrics (``train/loss``, ``val/…``, the names
``regnet fit`` logs), so MLflow's compare view lines trials up directly. After the study the parent gets
``optimization_history.png``, ``param_importances.png``, ``rotation_mae_vs_step.png`` (paper Fig. 4:
``val/rotation_mae_deg`` against training step, one colour per representation) and ``trials.csv``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import inspect
import itertools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
import warnings
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import mlflow
import numpy as np
import optuna
import sqlalchemy.exc
import torch
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.strategies.launchers import _MultiProcessingLauncher
from mlflow.exceptions import MlflowException
from optuna.distributions import CategoricalDistribution
from optuna.storages.journal import JournalFileBackend
from optuna.trial import FrozenTrial, TrialState
from optuna_integration import PyTorchLightningPruningCallback

from regnet_pl.data.datamodule import CalibrationDataModule
from regnet_pl.data.files import load_yaml, sha256_file
from regnet_pl.exits import program, say_error
from regnet_pl.geometry import REPRESENTATIONS, check_ranges
from regnet_pl.models.regnet import RegNet, fit_metrics
from regnet_pl.tracking import DEFAULT_TRACKING_URI, check_tracking_uri, first_line, provenance_tags, redact, ui_hint
from regnet_pl.training import ProgressBar, RegNetCLI, quiet_lightning, run_lightning_cli

DEFAULT_STORAGE = "optuna.journal"
FIG4_METRIC = "val/rotation_mae_deg"
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
# trials that hold (or will hold) a place in the budget: a worker stops when these reach n_trials
LIVE = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)
STUDY_NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]*"  # a sweep's name and --study-name
ERROR_ATTR = "error"  # a trial's user attribute: it failed on an error of its own, not interrupted
# faults of the machine rather than of the trial's values: its grid point runs again when the study is resumed
TRANSIENT_ERRORS = (torch.OutOfMemoryError, OSError, ConnectionError, MlflowException)

TOP_KEYS = ("name", "storage", "fit", "objective", "n_trials", "timeout_s", "sampler", "pruner", "space",
            "runs_dir")
FIT_KEYS = ("configs", "overrides")
OBJECTIVE_KEYS = ("metric", "direction")
PARAM_KINDS = ("choice", "uniform", "log_uniform", "int")
RANGE_KEYS = ("model.max_rotation_deg", "model.max_translation_m")
# the sweep sets these per trial: one MLflow child run and one output folder each
SWEEP_OWNED = ("trainer.logger", "trainer.default_root_dir", "checkpoint.dirpath")
SAMPLERS = {"tpe": optuna.samplers.TPESampler, "random": optuna.samplers.RandomSampler, "grid": None}
PRUNERS = {
    "none": optuna.pruners.NopPruner,
    "median": optuna.pruners.MedianPruner,
    "percentile": optuna.pruners.PercentilePruner,
    "successive_halving": optuna.pruners.SuccessiveHalvingPruner,
    "hyperband": optuna.pruners.HyperbandPruner,
    "threshold": optuna.pruners.ThresholdPruner,
}
# the swapped-image metrics need data.val_swap_images in the fit; a trial without them says so
OBJECTIVE_METRICS = fit_metrics(swap_images=True)
SWAP_METRICS = tuple(m for m in OBJECTIVE_METRICS if m not in fit_metrics())


# --------------------------------------------------------------------------------------- sweep file


def _fail(path: str, key: str, message: str) -> NoReturn:
    raise ValueError(f"{path}: {key}: {message}")


def _init_args(cls: type, exclude: Sequence[str] = ()) -> set[str]:
    names = set(inspect.signature(cls.__init__).parameters) - {"self", "args", "kwargs"}
    return names - set(exclude)


def fit_keys() -> dict[str, set[str]]:
    """Fields a sweep may set per section of ``regnet fit``'s config (linked data keys: from the model)."""
    return {
        "model": _init_args(RegNet, ["input_size"]),
        "data": _init_args(CalibrationDataModule, ["representation", "f", "max_rotation_deg",
                                                   "max_translation_m"]),
        "trainer": _init_args(Trainer),
        "checkpoint": _init_args(ModelCheckpoint),
        "progress_bar": _init_args(ProgressBar),
    }


def _check_fit_key(path: str, where: str, key: str, sections: Sequence[str]) -> None:
    if key == "seed_everything":
        return
    if key in SWEEP_OWNED:
        _fail(path, f"{where}.{key}", "is set by the sweep (one MLflow child run and folder per trial)")
    section, _, name = key.partition(".")
    fields = fit_keys()
    if section not in sections or not name or "." in name:
        _fail(path, f"{where}.{key}", f"unknown parameter: use seed_everything or <section>.<argument> with "
                                      f"section one of {', '.join(sections)}")
    if name not in fields[section]:
        _fail(path, f"{where}.{key}", f"unknown parameter: {section} has no argument {name!r} "
                                      f"(known: {', '.join(sorted(fields[section]))})")


def _number(path: str, key: str, value: Any, integer: bool = False) -> float:
    ok = isinstance(value, int) if integer else isinstance(value, int | float)
    if isinstance(value, bool) or not ok or not math.isfinite(value):
        _fail(path, key, f"must be a finite {'integer' if integer else 'number'}, got {value!r}")
    return value


def range_label(max_rotation_deg: float, max_translation_m: float) -> str:
    """Optuna/MLflow value of a ``range`` choice, e.g. ``20deg/1.5m``."""
    return f"{max_rotation_deg:g}deg/{max_translation_m:g}m"


@dataclass(frozen=True)
class Param:
    """One search-space dimension: ``name`` is a dotted fit key, ``seed_everything`` or ``range``."""

    name: str
    kind: str
    choices: tuple[Any, ...] = ()
    low: float = 0.0
    high: float = 0.0
    ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def suggest(self, trial: optuna.Trial) -> Any:
        if self.kind == "choice":
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.kind == "int":
            return trial.suggest_int(self.name, int(self.low), int(self.high))
        return trial.suggest_float(self.name, self.low, self.high, log=self.kind == "log_uniform")

    def fit_values(self, value: Any) -> dict[str, Any]:
        """Fit config keys this value sets."""
        if self.name == "range":
            return dict(zip(RANGE_KEYS, self.ranges[value], strict=True))
        return {self.name: value}

    def first(self) -> Any:
        return self.extremes()[0]

    def extremes(self) -> tuple[Any, ...]:
        """Every choice, or both ends of a numeric range: the values a config check must try."""
        if self.kind == "choice":
            return tuple(self.choices)
        return (int(self.low), int(self.high)) if self.kind == "int" else (self.low, self.high)


def _param(path: str, name: str, spec: Any) -> Param:
    key = f"space.{name}"
    if not isinstance(spec, Mapping) or len(spec) != 1 or next(iter(spec)) not in PARAM_KINDS:
        _fail(path, key, f"must be a mapping with exactly one of {', '.join(PARAM_KINDS)}, got {spec!r}")
    kind, value = next(iter(spec.items()))
    key = f"{key}.{kind}"
    if kind == "choice":
        if not isinstance(value, list):
            _fail(path, key, f"must be a list of values, got {value!r} (one value: [{value!r}])")
        if not value:
            _fail(path, key, "empty choice list (need at least one value)")
        if name == "range":
            ranges: dict[str, tuple[float, float]] = {}
            for i, pair in enumerate(value):
                if not isinstance(pair, list) or len(pair) != 2:
                    _fail(path, f"{key}[{i}]", f"must be [max_rotation_deg, max_translation_m], got {pair!r}")
                deg, m = (_number(path, f"{key}[{i}]", v) for v in pair)
                try:
                    check_ranges(deg, m)
                except ValueError as err:
                    _fail(path, f"{key}[{i}]", str(err))
                ranges[range_label(deg, m)] = (float(deg), float(m))
            if len(ranges) != len(value):
                _fail(path, key, f"duplicate ranges in {value!r}")
            return Param(name, kind, tuple(ranges), ranges=ranges)
        for i, v in enumerate(value):
            if v is not None and not isinstance(v, str | int | float | bool):
                _fail(path, f"{key}[{i}]", f"choices must be numbers, strings, booleans or null, got {v!r}")
        if len(set(map(repr, value))) != len(value):
            _fail(path, key, f"duplicate choices in {value!r}")
        return Param(name, kind, tuple(value))
    if not isinstance(value, list) or len(value) != 2:
        _fail(path, key, f"must be [low, high], got {value!r}")
    low, high = (_number(path, key, v, integer=kind == "int") for v in value)
    if low >= high:
        _fail(path, key, f"low must be < high, got [{low!r}, {high!r}]")
    if kind == "log_uniform" and low <= 0:
        _fail(path, key, f"log_uniform needs low > 0, got {low!r}")
    return Param(name, kind, low=low, high=high)


def _component(path: str, key: str, spec: Any, table: Mapping[str, Any], default: str) -> tuple[str, dict]:
    spec = {"type": default} if spec is None else spec
    if not isinstance(spec, Mapping):
        _fail(path, key, f"must be a mapping with 'type' and its arguments, got {spec!r}")
    args = dict(spec)
    kind = args.pop("type", default)
    if kind not in table:
        _fail(path, f"{key}.type", f"unknown {key} {kind!r} (one of {', '.join(table)})")
    return kind, args


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file; see ``sweeps/README.md`` for the schema."""

    path: str
    name: str
    configs: tuple[str, ...]
    overrides: Mapping[str, Any]
    space: Mapping[str, Param]
    metric: str = FIG4_METRIC
    direction: str = "minimize"
    n_trials: int = 1
    timeout_s: float | None = None
    sampler: str = "tpe"
    sampler_args: Mapping[str, Any] = field(default_factory=dict)
    pruner: str = "none"
    pruner_args: Mapping[str, Any] = field(default_factory=dict)
    storage: str = DEFAULT_STORAGE
    runs_dir: str = "runs/sweeps"
    text: str = ""  # the file as read, logged with the study (it may be edited while the study runs)

    def make_sampler(self, seed: int | None = None) -> optuna.samplers.BaseSampler:
        """The sampler; ``seed`` replaces the file's seed (several workers need different ones)."""
        if self.sampler == "grid":
            return CoverGridSampler({k: p.choices for k, p in self.space.items()})
        args = dict(self.sampler_args)
        if seed is not None:
            args["seed"] = seed
        return SAMPLERS[self.sampler](**args)

    def make_pruner(self) -> optuna.pruners.BasePruner:
        return PRUNERS[self.pruner](**self.pruner_args)

    def identity(self) -> str:
        """What a resumed study must share with the one in storage (JSON): the fit configs by path and by
        content, overrides, space and objective."""
        space = {k: {"kind": p.kind, "choices": list(p.choices), "low": p.low, "high": p.high}
                 for k, p in self.space.items()}
        contents = {c: sha256_file(c) for c in self.configs}
        return json.dumps({"configs": list(self.configs), "config_sha256": contents, "overrides": dict(self.overrides),
                           "space": space, "metric": self.metric, "direction": self.direction}, sort_keys=True,
                          default=str)

    def differences(self, stored: str) -> list[str]:
        """What differs between this sweep and the ``stored`` identity of a study (a study created before the
        configs' contents were recorded is compared without them)."""
        have, want = json.loads(stored), json.loads(self.identity())
        if "config_sha256" not in have:
            want.pop("config_sha256")
        elif have["configs"] == want["configs"]:
            changed = [c for c in want["configs"] if have["config_sha256"].get(c) != want["config_sha256"][c]]
            if changed and all(have[k] == want[k] for k in have if k != "config_sha256"):
                return [f"{c} was edited since" for c in changed]
        return [k for k in sorted(want) if have.get(k) != want[k]]

    def describe(self, seed: int | None = None) -> dict[str, str]:
        """The parent run's tags; ``seed``: --seed, which replaces the file's."""
        sampler = {"type": self.sampler, **self.sampler_args, **({} if seed is None else {"seed": seed})}
        return {"sweep.file": self.path, "sweep.metric": self.metric, "sweep.direction": self.direction,
                "sweep.sampler": json.dumps(sampler),
                "sweep.pruner": json.dumps({"type": self.pruner, **self.pruner_args})}


def load_sweep(path: str | os.PathLike[str]) -> Sweep:
    """Read and validate a sweep file; every problem is a ``ValueError`` naming the file and key."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"sweep file not found: {path}")
    raw = load_yaml(path)  # a DataError (ValueError) naming the file
    text = Path(path).read_text(encoding="utf-8")
    if not isinstance(raw, Mapping):
        raise ValueError(f"{path}: a sweep file is a mapping with keys {', '.join(TOP_KEYS)}")
    for key in raw:
        if key not in TOP_KEYS:
            _fail(path, str(key), f"unknown key (known: {', '.join(TOP_KEYS)})")
    for key in ("name", "fit", "n_trials", "space"):
        if key not in raw:
            _fail(path, key, "missing")

    name = raw["name"]
    if not isinstance(name, str) or not re.fullmatch(STUDY_NAME, name):
        _fail(path, "name", f"must be letters, digits, '_', '.', '-', got {name!r}")

    fit = raw["fit"]
    if not isinstance(fit, Mapping):
        _fail(path, "fit", f"must be a mapping with {', '.join(FIT_KEYS)}")
    for key in fit:
        if key not in FIT_KEYS:
            _fail(path, f"fit.{key}", f"unknown key (known: {', '.join(FIT_KEYS)})")
    configs = fit.get("configs")
    if not isinstance(configs, list) or not configs or not all(isinstance(c, str) for c in configs):
        _fail(path, "fit.configs", f"must be a non-empty list of fit config files, got {configs!r}")
    for i, config in enumerate(configs):
        if not os.path.isfile(config):
            _fail(path, f"fit.configs[{i}]", f"{config} not found (paths are relative to the working "
                                            f"directory, {os.getcwd()})")
    overrides = fit.get("overrides") or {}
    if not isinstance(overrides, Mapping):
        _fail(path, "fit.overrides", f"must be a mapping of dotted fit keys to values, got {overrides!r}")
    for key in overrides:
        _check_fit_key(path, "fit.overrides", str(key), ("model", "data", "trainer", "checkpoint",
                                                          "progress_bar"))

    space_raw = raw["space"]
    if not isinstance(space_raw, Mapping) or not space_raw:
        _fail(path, "space", "must be a non-empty mapping of parameters to distributions")
    space: dict[str, Param] = {}
    for key, spec in space_raw.items():
        key = str(key)
        if key != "range":
            _check_fit_key(path, "space", key, ("model", "data", "trainer"))
        if key in overrides:
            _fail(path, f"space.{key}", "is also in fit.overrides: set it in one place")
        space[key] = _param(path, key, spec)
    if "range" in space:
        for key in RANGE_KEYS:
            if key in space or key in overrides:
                _fail(path, "space.range", f"sets {key}: remove {key} from the sweep or drop range")

    objective = raw.get("objective") or {}
    if not isinstance(objective, Mapping):
        _fail(path, "objective", f"must be a mapping with {', '.join(OBJECTIVE_KEYS)}")
    for key in objective:
        if key not in OBJECTIVE_KEYS:
            _fail(path, f"objective.{key}", f"unknown key (known: {', '.join(OBJECTIVE_KEYS)})")
    metric = objective.get("metric", FIG4_METRIC)
    if metric not in OBJECTIVE_METRICS:
        _fail(path, "objective.metric", f"unknown metric {metric!r} (one of {', '.join(OBJECTIVE_METRICS)})")
    direction = objective.get("direction", "minimize")
    if direction not in ("minimize", "maximize"):
        _fail(path, "objective.direction", f"must be minimize or maximize, got {direction!r}")
    mode = overrides.get("checkpoint.mode", _mode(direction))
    if overrides.get("checkpoint.monitor", metric) == metric and mode != _mode(direction):
        # the trial's value would be its worst validation's
        _fail(path, "fit.overrides.checkpoint.mode", f"{mode!r} ranks {metric} against the objective's "
                                                     f"direction {direction}: use {_mode(direction)!r} or drop it")

    n_trials = raw["n_trials"]
    if isinstance(n_trials, bool) or not isinstance(n_trials, int) or n_trials < 1:
        _fail(path, "n_trials", f"must be an integer >= 1, got {n_trials!r}")
    timeout_s = raw.get("timeout_s")
    if timeout_s is not None and _number(path, "timeout_s", timeout_s) <= 0:
        _fail(path, "timeout_s", f"must be > 0 seconds or null, got {timeout_s!r}")

    sampler, sampler_args = _component(path, "sampler", raw.get("sampler"), SAMPLERS, "tpe")
    if sampler == "grid":
        if sampler_args:
            _fail(path, "sampler", f"grid takes no arguments (it visits every point), got {sampler_args}")
        for key, p in space.items():
            if p.kind != "choice":
                _fail(path, f"space.{key}", "the grid sampler needs choice parameters only")
    else:
        _check_args(path, "sampler", SAMPLERS[sampler], sampler_args)
    pruner, pruner_args = _component(path, "pruner", raw.get("pruner"), PRUNERS, "none")
    _check_args(path, "pruner", PRUNERS[pruner], pruner_args)

    representations = space["model.representation"].choices if "model.representation" in space else (
        overrides.get("model.representation"),)
    if "model.f" in space and "euler_range" in representations:
        warnings.warn(f"{path}: space.model.f: euler_range never uses f (its angles are divided by the range), so its "
                      "trials at different f train the same network", stacklevel=2)

    storage = raw.get("storage", DEFAULT_STORAGE)
    runs_dir = raw.get("runs_dir", "runs/sweeps")
    for key, value in (("storage", storage), ("runs_dir", runs_dir)):
        if not isinstance(value, str) or not value:
            _fail(path, key, f"must be a non-empty string, got {value!r}")
    return Sweep(path=path, text=text, name=name, configs=tuple(configs), overrides=dict(overrides),
                 space=space, metric=metric, direction=direction, n_trials=n_trials, timeout_s=timeout_s,
                 sampler=sampler, sampler_args=sampler_args, pruner=pruner, pruner_args=pruner_args,
                 storage=storage, runs_dir=runs_dir)


@contextlib.contextmanager
def _quiet_experimental() -> Iterator[None]:
    """Optuna's ExperimentalWarning off: it warns of the features a sweep relies on (heartbeats, stale trials,
    some samplers and plots) on every use, which tells a user nothing to act on."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        yield


def _check_args(path: str, key: str, cls: type, args: Mapping[str, Any]) -> None:
    known = _init_args(cls)
    for name in args:
        if name not in known:
            _fail(path, f"{key}.{name}",
                  f"unknown argument of {cls.__name__} (known: {', '.join(sorted(known))})")
    try:
        with _quiet_experimental():
            cls(**args)
    except (TypeError, ValueError) as err:
        _fail(path, key, f"{cls.__name__}({args}) rejected: {err}")


class CoverGridSampler(optuna.samplers.BaseSampler):
    """Every combination of the choice parameters (the last one varies fastest), then again, fewest first.

    Unlike Optuna's GridSampler an interrupted trial (recorded as failed: Ctrl-C, SIGTERM, a worker killed) or
    one stopped by a fault of the machine (out of memory, a file or the tracking server out of reach) does not use
    up its grid point: the study reruns that point when it is resumed. A trial that failed on an error of its
    own (it diverged, its settings were refused) does: run again, it fails again, and the rest of the grid would
    never run. Points are chosen from the trials in storage, so workers on one study share
    the grid.
    """

    def __init__(self, space: Mapping[str, Sequence[Any]]) -> None:
        self._names = list(space)
        self._distributions = {k: CategoricalDistribution(list(v)) for k, v in space.items()}
        self._points = list(itertools.product(*space.values()))

    def infer_relative_search_space(self, study: optuna.Study, trial: FrozenTrial) -> dict[str, Any]:
        return dict(self._distributions)

    def sample_relative(self, study: optuna.Study, trial: FrozenTrial, search_space: dict[str, Any]) -> dict:
        if not search_space:
            return {}
        others = [t for t in study.get_trials(deepcopy=False, states=(*LIVE, TrialState.FAIL))
                  if t.number != trial.number and (t.state != TrialState.FAIL or ERROR_ATTR in t.user_attrs)]
        taken = Counter(tuple(t.params.get(k) for k in self._names) for t in others if t.params)
        # a trial started a moment before this one has not written its point yet: it takes the first of the
        # least-taken points, so this one the next (two workers released together both took the first)
        ahead = sum(1 for t in others if not t.params and t.number < trial.number)
        ordered = sorted(self._points, key=lambda p: taken[p])  # stable: grid order within a count
        return dict(zip(self._names, ordered[ahead % len(ordered)], strict=True))

    def sample_independent(self, study: optuna.Study, trial: FrozenTrial, param_name: str,
                           param_distribution: Any) -> Any:
        raise ValueError(f"grid sampler: {param_name!r} is not in the sweep's space")


# ------------------------------------------------------------------------------------------ storage


def open_storage(spec: str, workers: int = 1,
                 on_stale: Callable[[optuna.Study, FrozenTrial], None] | None = None) -> optuna.storages.BaseStorage:
    """``spec``: an RDB URL (``postgresql://…``, ``sqlite:///…``) or a journal file path (one machine).

    ``on_stale``: called for each trial of an RDB whose heartbeat stopped (its worker died, on any machine)
    once the storage has failed it."""
    if "://" not in spec:
        if re.match(r"(sqlite|postgres(ql)?|mysql|mariadb|oracle|mssql)(\+\w+)?:", spec):
            # "sqlite:x.db" or "postgresql:/host/db" would otherwise become a journal file of that name
            raise ValueError(f"--storage {redact(spec)}: looks like a database URL without '://' (e.g. "
                             f"sqlite:///study.db, postgresql://user:password@host:5432/db); a journal file "
                             f"path has no 'scheme:' prefix")
        return optuna.storages.JournalStorage(JournalFileBackend(spec))
    if spec.startswith("sqlite") and workers > 1:
        raise ValueError(
            f"--storage {spec} with --workers {workers}: SQLite is not safe for several writing processes; "
            f"use a journal file (--storage {DEFAULT_STORAGE}) on one machine or PostgreSQL "
            f"(--storage postgresql://user:password@host:5432/db) for several machines"
        )
    try:
        with _quiet_experimental():
            # heartbeats turn the trials of a killed worker (left RUNNING) into failed ones after the grace
            # period
            return optuna.storages.RDBStorage(spec, heartbeat_interval=60, grace_period=180,
                                              heartbeat_stale_trial_callback=on_stale)
    except ImportError as err:
        raise ValueError(f"--storage {redact(spec)}: no database driver ({err}); for PostgreSQL: "
                         f"pip install -e '.[postgres]' in the regnet-pl checkout") from None
    except sqlalchemy.exc.SQLAlchemyError as err:
        reason = str(getattr(err, "orig", None) or err).strip().splitlines()[0]
        raise ValueError(f"--storage {redact(spec)}: cannot open the database ({reason})") from None


# ------------------------------------------------------------------------------------------- MLflow


STUDY_KEY = "regnet.study_key"


def open_study(storage: optuna.storages.BaseStorage, name: str, direction: str,
               wait_s: float = 30.0) -> tuple[optuna.Study, str]:
    """The study ``name`` in ``storage``, created with ``direction`` if it is new, and its key: a random id
    the creating process stores with it, which tells its MLflow parent run from that of an earlier study
    of the same name. A process that finds the study just created waits up to ``wait_s`` for the key."""
    try:
        study = optuna.create_study(study_name=name, storage=storage, direction=direction)
        study.set_user_attr(STUDY_KEY, uuid.uuid4().hex)
    except optuna.exceptions.DuplicatedStudyError:
        study = optuna.load_study(study_name=name, storage=storage)
    deadline = time.monotonic() + wait_s
    while (key := study.user_attrs.get(STUDY_KEY)) is None:
        if study.get_trials(deepcopy=False) or time.monotonic() > deadline:
            study.set_user_attr(STUDY_KEY, uuid.uuid4().hex)  # a study of an earlier regnet-pl gets its key now
        else:
            time.sleep(0.5)
        study = optuna.load_study(study_name=name, storage=storage)
    return study, key


def experiment_id(client: mlflow.MlflowClient, name: str) -> str:
    """The MLflow experiment named ``name`` (created, or restored when it was deleted in the UI)."""
    experiment = client.get_experiment_by_name(name)
    if experiment is not None:
        if experiment.lifecycle_stage == "deleted":
            client.restore_experiment(experiment.experiment_id)
        return experiment.experiment_id
    try:
        return client.create_experiment(name)
    except MlflowException:  # another worker created it first
        return client.get_experiment_by_name(name).experiment_id


def parent_run(client: mlflow.MlflowClient, exp_id: str, study_name: str, study_key: str) -> str:
    """The study's parent run: found by its tags, else created (a twin created concurrently is removed).

    ``study_key``: the study's own id (:func:`open_study`). By its name alone, a new study of an old name (its
    journal file deleted, or in another storage) went on in the old study's parent run."""
    query = (f"tags.`regnet.study` = '{study_name}' AND tags.`regnet.study_key` = '{study_key}' AND "
             f"tags.`regnet.role` = 'study'")

    def oldest() -> str | None:
        runs = client.search_runs([exp_id], query, order_by=["attributes.start_time ASC"], max_results=1)
        return runs[0].info.run_id if runs else None

    run_id = oldest()
    if run_id is None:
        mine = client.create_run(exp_id, run_name=study_name, tags={
            "regnet.study": study_name, "regnet.study_key": study_key, "regnet.role": "study"}).info.run_id
        run_id = oldest()
        if run_id != mine:
            client.delete_run(mine)
    return run_id


# -------------------------------------------------------------------------------------------- trials


def _fit_cli(args: list[str]) -> RegNetCLI:
    # `regnet fit`'s construction without running a subcommand, raising instead of exiting on a config
    # error so the trial is recorded as failed
    return run_lightning_cli(args, run=False, parser_kwargs={"exit_on_error": False})


def _arg(key: str, value: Any) -> str:
    # jsonargparse takes a string as it is and parses anything else as YAML, of which JSON is a subset
    return f"--{key}={value if isinstance(value, str) else json.dumps(value)}"


def fit_args(sweep: Sweep, values: Mapping[str, Any], trial_dir: Path, logger: Any) -> list[str]:
    """The ``regnet fit`` arguments of one trial (``values``: fit key → value, after the space)."""
    args = [a for c in sweep.configs for a in ("--config", c)]
    args += [_arg(k, v) for k, v in sweep.overrides.items()]
    if any(k in values for k in RANGE_KEYS):
        # a config's perturbation file holds draws for one range: each range validates on draws from its own
        # range, fixed by data.seed. An overridden file is the user's choice; the other one is still the config's
        args += [_arg(k, None) for k in ("data.val_perturbations", "data.test_perturbations")
                 if k not in sweep.overrides]
    args += [_arg(k, v) for k, v in values.items()]
    args += [_arg("trainer.logger", logger), _arg("trainer.default_root_dir", str(trial_dir)),
             _arg("checkpoint.dirpath", str(trial_dir / "checkpoints"))]
    if sweep.overrides.get("checkpoint.monitor", sweep.metric) == sweep.metric:
        # the trial's value is its best checkpoint's: ranked in the objective's direction (load_sweep refuses
        # a checkpoint.mode against it)
        args += [_arg(k, v) for k, v in (("checkpoint.monitor", sweep.metric),
                                         ("checkpoint.mode", _mode(sweep.direction))) if k not in sweep.overrides]
    return args


def _mode(direction: str) -> str:
    return "min" if direction == "minimize" else "max"


def check_distributed(sweep: Sweep, trainer: Trainer, storage: str) -> None:
    """Refuse trials on several devices that cannot run inside this process (the sweep's own).

    Lightning's ``ddp`` (also its choice for ``devices: auto`` on a multi-GPU machine) starts the whole
    command again for every rank, so each rank ran a sweep of its own with trials of other values; a cluster launcher
    (``num_nodes`` > 1) does the same. ``ddp_spawn`` runs only the fit in its processes, and Optuna's
    pruning callback follows such a trial only through an RDB storage.
    """
    if trainer.world_size <= 1:
        return
    where = f"{sweep.path}: trials on {trainer.num_devices} device(s) × {trainer.num_nodes} node(s)"
    one_device = ("set trainer.devices: 1 in fit.overrides and run trials side by side with --workers N "
                  "(each worker gets its share of the GPUs)")
    if trainer.num_nodes > 1:
        raise ValueError(f"{where}: a sweep runs its trials in its own process; for several machines run one "
                         f"`regnet sweep` per machine on one PostgreSQL study instead, or {one_device}")
    if not isinstance(trainer.strategy.launcher, _MultiProcessingLauncher):
        raise ValueError(f"{where}: strategy {type(trainer.strategy).__name__} starts the command again on "
                         f"every rank, and each rank would run a sweep of its own; {one_device}, or set "
                         f"trainer.strategy: ddp_spawn with an RDB storage (--storage sqlite:///optuna.db, "
                         f"postgresql://…)")
    if "://" not in storage:
        raise ValueError(f"{where}: Optuna's pruning callback follows a DDP trial only through an RDB storage, "
                         f"not the journal file {storage}: --storage sqlite:///optuna.db (one worker) or "
                         f"postgresql://…")


def preflight(sweep: Sweep, storage: str) -> None:
    """Build the first point's fit (model, data, trainer) and open its drives, then the fit of every other
    choice and range end, one dimension at a time: config errors surface once, before any trial."""
    first: dict[str, Any] = {}
    for p in sweep.space.values():
        first.update(p.fit_values(p.first()))
    with tempfile.TemporaryDirectory() as tmp:
        try:
            cli = _fit_cli(fit_args(sweep, first, Path(tmp), False))
            cli.before_fit()  # what `regnet fit` checks before training (checkpoint.monitor)
            for split in ("train", "val"):
                if cli.datamodule.entries[split]:
                    cli.datamodule.sources(split)
        except Exception as err:  # whatever stops this fit would fail every trial
            raise ValueError(f"{sweep.path}: the fit config of the first trial is rejected: "
                             f"{type(err).__name__}: {err}") from None
        check_distributed(sweep, cli.trainer, storage)
        for name, p in sweep.space.items():
            for value in p.extremes()[1:]:
                try:
                    _fit_cli(fit_args(sweep, {**first, **p.fit_values(value)}, Path(tmp), False))
                except Exception as err:  # a trial that draws this value would fail
                    raise ValueError(f"{sweep.path}: space.{name}: the fit config with {value!r} is rejected: "
                                     f"{type(err).__name__}: {err}") from None


class TrackingLost(RuntimeError):
    """A trial's MLflow calls failed (the tracking store went away): its worker stops."""


class Objective:
    """One trial = one ``regnet fit`` with the trial's values, logged to its own MLflow child run."""

    def __init__(self, sweep: Sweep, n_trials: int, study_name: str, tracking_uri: str,
                 parent_id: str, sampler_seed: int | None = None) -> None:
        self.sweep = sweep
        self.sampler_seed = sampler_seed  # this worker's (worker_seed): with the trial number, it draws the values
        self.n_trials = n_trials
        self.study_name = study_name
        self.tracking_uri = tracking_uri
        self.parent_id = parent_id
        self.client = mlflow.MlflowClient(tracking_uri)
        self.experiment_id = self.client.get_run(parent_id).info.experiment_id

    def __call__(self, trial: optuna.Trial) -> float:
        try:
            return self._trial(trial)
        except MlflowException as err:
            # the tracking store is gone (a server that went away): every further trial failed alike, each after
            # MLflow's retries and with a traceback of hundreds of lines, until the worker's budget of attempts was
            # spent. This worker stops; the trial is recorded as failed and its grid point runs again on resume
            trial.study.stop()
            raise TrackingLost(f"MLflow {redact(self.tracking_uri)}: {first_line(err)}; this worker stops: run the "
                               "same command again to resume the study once the tracking store answers") from None

    def _trial(self, trial: optuna.Trial) -> float:
        earlier = [t for t in trial.study.get_trials(deepcopy=False, states=LIVE) if t.number < trial.number]
        if len(earlier) >= self.n_trials:
            # another worker took the budget's last place between our check and this trial's start
            trial.study.stop()
            trial.set_user_attr("surplus", True)  # not a failure of the sweep: summarize leaves it out
            raise RuntimeError(f"surplus trial: the study already has {self.n_trials} trials")
        chosen = {name: p.suggest(trial) for name, p in self.sweep.space.items()}
        values: dict[str, Any] = {}
        for name, p in self.sweep.space.items():
            values.update(p.fit_values(chosen[name]))
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        if self.sampler_seed is not None:
            trial.set_user_attr("sampler_seed", self.sampler_seed)

        run = self.client.create_run(
            self.experiment_id, run_name=trial_run_name(trial.number, chosen),
            tags={"mlflow.parentRunId": self.parent_id, "regnet.study": self.study_name,
                  "regnet.role": "trial", "optuna.trial_number": str(trial.number),
                  "optuna.worker": trial.user_attrs["worker"], **provenance_tags(),
                  **({} if self.sampler_seed is None else {"optuna.sampler_seed": str(self.sampler_seed)})},
        )
        run_id = run.info.run_id
        trial_dir = Path(self.sweep.runs_dir) / self.study_name / f"trial-{trial.number:03d}"
        logger = {"class_path": "lightning.pytorch.loggers.MLFlowLogger",
                  "init_args": {"tracking_uri": self.tracking_uri, "run_id": run_id, "log_model": False}}
        state, status = "FAIL", "FAILED"
        try:
            trial.set_user_attr("mlflow_run_id", run_id)
            # model.* and data.* reach MLflow as the fit's hyperparameters; log the rest under the sweep's names
            for name, value in chosen.items():
                if not name.startswith(("model.", "data.")):
                    self.client.log_param(run_id, name, value)
            cli = _fit_cli(fit_args(self.sweep, values, trial_dir, logger))
            pruning = PyTorchLightningPruningCallback(trial, monitor=self.sweep.metric)
            cli.trainer.callbacks.insert(0, pruning)
            try:
                with quiet_lightning():
                    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
            except SystemExit as exit_:
                # Lightning turns Ctrl-C into sys.exit(1) and ignores further SIGINTs: hand Optuna the
                # interrupt back so the trial is recorded as failed and the study stops, resumable
                signal.signal(signal.SIGINT, signal.default_int_handler)
                raise KeyboardInterrupt from exit_
            # in ddp_spawn the callback only stops the ranks and leaves the verdict in the storage: without
            # this, a pruned trial was recorded as complete with the value of the epoch it stopped at
            pruning.check_pruned()
            value = cli.trainer.callback_metrics.get(self.sweep.metric)
            if value is None:
                hint = ("set data.val_swap_images: true in fit.overrides" if self.sweep.metric in SWAP_METRICS
                        else "does it validate (data.val, trainer.limit_val_batches, trainer.max_epochs)?")
                raise ValueError(f"trial {trial.number}: the fit logged no {self.sweep.metric}: {hint}")
            ckpt = cli.trainer.checkpoint_callback
            best_score = None if ckpt is None or ckpt.monitor != self.sweep.metric else _best_score(ckpt)
            if best_score is not None:
                # the trial's value is that of the checkpoint it names, not of its last validation
                trial.set_user_attr("last_value", float(value))
                value = best_score
            if not math.isfinite(float(value)):
                raise ValueError(f"trial {trial.number}: {self.sweep.metric} is {float(value)} (diverged?)")
            # the value Optuna ranks the trial by (its best checkpoint's), beside the last one MLflow's table shows
            self.client.log_metric(run_id, "optuna/value", float(value))
            best = ckpt.best_model_path if ckpt is not None else ""
            if best:
                trial.set_user_attr("checkpoint", best)
                self.client.set_tag(run_id, "checkpoint", best)
            state, status = "COMPLETE", "FINISHED"
            return float(value)
        except optuna.TrialPruned:
            state, status = "PRUNED", "KILLED"
            raise
        except KeyboardInterrupt:
            status = "KILLED"
            raise
        except Exception as err:
            self.client.set_tag(run_id, "error", f"{type(err).__name__}: {err}"[:5000])
            if not isinstance(err, TRANSIENT_ERRORS):  # its grid point is used up; a passing fault's is not
                trial.set_user_attr(ERROR_ATTR, f"{type(err).__name__}: {err}"[:500])
            raise
        finally:
            self.client.set_tag(run_id, "optuna.state", state)
            self.client.set_terminated(run_id, status)


def trial_run_name(number: int, chosen: Mapping[str, Any], limit: int = 120) -> str:
    """A trial's MLflow run name: its number and the values it drew (``trial-003 representation=quaternion
    seed_everything=1``), so that runs compared in the UI say what they compare."""
    def short(value: Any) -> str:
        if isinstance(value, float):
            return f"{value:.3g}"
        if isinstance(value, list | tuple):
            return "/".join(map(short, value))
        return str(value)

    unused = {"model.f"} if chosen.get("model.representation") == "euler_range" else set()  # it ignores f
    name = " ".join([f"trial-{number:03d}", *(f"{k.rsplit('.', 1)[-1]}={short(v)}" for k, v in chosen.items()
                                             if k not in unused)])
    return name if len(name) <= limit else name[:limit - 1] + "…"


def _best_score(ckpt: ModelCheckpoint) -> float | None:
    """The monitored value of the checkpoint's best model, None if it kept none."""
    if ckpt.best_model_score is not None:
        return float(ckpt.best_model_score)
    if not ckpt.best_model_path or not Path(ckpt.best_model_path).is_file():
        return None
    # ddp_spawn hands the path of rank 0's best checkpoint back to this process, not its score: that
    # checkpoint holds the score in its ModelCheckpoint state
    state = torch.load(ckpt.best_model_path, map_location="cpu", weights_only=True, mmap=True)
    for callback in state.get("callbacks", {}).values():
        if callback.get("best_model_path") == ckpt.best_model_path and callback.get("best_model_score") is not None:
            return float(callback["best_model_score"])
    return None


def _worker_exited(worker: str) -> bool:
    """Whether ``worker`` (``host:pid``, a trial's user attribute) was a process of this machine that is gone;
    False for another machine's, which cannot be told from here."""
    host, _, pid = worker.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


def fail_dead_trials(study: optuna.Study, storage: optuna.storages.BaseStorage,
                     client: mlflow.MlflowClient) -> list[int]:
    """Mark failed the RUNNING trials whose worker on this machine has exited without recording their end
    (SIGKILL, out of memory), and end their MLflow runs; → their numbers.

    Such a trial holds a place in the budget and, with the grid sampler, its grid point: a journal file has
    no heartbeat to fail it, and an RDB's fails it only after the grace period."""
    dead = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker = str(t.user_attrs.get("worker", ""))
        if not _worker_exited(worker):
            continue
        try:
            storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)  # as optuna's fail_stale_trials
        except optuna.exceptions.UpdateFinishedTrialError:
            continue  # it ended meanwhile
        dead.append(t.number)
        print(f"{program()} sweep: trial {t.number} was left running by worker {worker}, which has exited: "
              f"recorded as failed", file=sys.stderr)
        _fail_run(client, t, f"worker {worker} exited during the trial")
    return dead


def _fail_run(client: mlflow.MlflowClient, trial: FrozenTrial, error: str) -> None:
    """End the MLflow run of a trial that its worker could not end; a run in another machine's MLflow store
    (each may log to its own) is left to it."""
    if not (run_id := trial.user_attrs.get("mlflow_run_id")):
        return
    try:
        client.set_tag(run_id, "optuna.state", "FAIL")
        client.set_tag(run_id, "error", error)
        client.set_terminated(run_id, "FAILED")
    except MlflowException:
        pass


def _end_stale_run(tracking_uri: str, study: optuna.Study, trial: FrozenTrial) -> None:
    worker = trial.user_attrs.get("worker", "?")
    print(f"{program()} sweep: trial {trial.number} of worker {worker} sent no heartbeat for the grace period: "
          f"recorded as failed", file=sys.stderr)
    _fail_run(mlflow.MlflowClient(tracking_uri), trial, f"worker {worker} stopped sending heartbeats")


def _on_stale(tracking_uri: str) -> Callable[[optuna.Study, FrozenTrial], None]:
    """The storage's callback for a trial failed by its heartbeat: it ends the trial's MLflow run. A partial,
    not a closure: ddp_spawn pickles the storage with the trial."""
    return functools.partial(_end_stale_run, tracking_uri)


def run_worker(sweep: Sweep, storage: str, study_name: str, n_trials: int, tracking_uri: str, parent_id: str,
               seed: int | None, index: int = 0) -> None:
    """Run trials of the study until it has ``n_trials`` finished ones (this and any other worker's).

    ``seed``: the sampler's (None: the sweep file's); ``index``: this worker's among those of its command."""
    study = optuna.load_study(study_name=study_name, storage=open_storage(storage, on_stale=_on_stale(tracking_uri)),
                              pruner=sweep.make_pruner())
    # an RDB's heartbeats fail a dead worker's trial (another machine's too) only when a trial starts: a study whose
    # points were all drawn started none, and ended short of its budget with the dead trial RUNNING
    with _quiet_experimental():
        optuna.storages.fail_stale_trials(study)
    sampler_seed = worker_seed(sweep, seed, index, len(study.get_trials(deepcopy=False)))
    study.sampler = sweep.make_sampler(sampler_seed)
    finished = len(study.get_trials(deepcopy=False, states=FINISHED))
    remaining = n_trials - finished
    if remaining <= 0:
        print(f"{program()} sweep: study {study_name!r} already has {finished} finished trials (n_trials "
              f"{n_trials}); raise --n-trials to run more", file=sys.stderr)
        return
    study.optimize(
        Objective(sweep, n_trials, study_name, tracking_uri, parent_id, sampler_seed),
        n_trials=remaining,  # bounds this worker's attempts when trials keep failing
        timeout=sweep.timeout_s,
        callbacks=[optuna.study.MaxTrialsCallback(n_trials, states=LIVE)],
        catch=(Exception,),
        gc_after_trial=True,
    )


# ----------------------------------------------------------------------------------------- artifacts


def plot_rotation_mae(client: mlflow.MlflowClient, trials: Sequence[FrozenTrial], space: Mapping[str, Param]):
    """Paper Fig. 4: ``val/rotation_mae_deg`` against training step, one colour per representation."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5), layout="constrained")
    ax = fig.add_subplot()
    colours = dict(zip(REPRESENTATIONS, ("tab:blue", "tab:purple", "tab:orange", "tab:green"), strict=True))
    drawn = Counter()
    for t in sorted(trials, key=lambda t: t.number):
        run_id = t.user_attrs.get("mlflow_run_id")
        if t.state not in FINISHED or run_id is None:
            continue
        history = sorted(client.get_metric_history(run_id, FIG4_METRIC), key=lambda m: m.step)
        if not history:
            continue
        representation = client.get_run(run_id).data.params.get("representation", "?")
        extra = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                          for k, v in t.params.items() if k != "model.representation" and k in space)
        label = f"{representation} (trial {t.number}{', ' + extra if extra else ''}"
        label += ", pruned)" if t.state == TrialState.PRUNED else ")"
        ax.plot([m.step for m in history], [m.value for m in history], marker=".",
                color=colours.get(representation, "k"), label=label,
                linestyle=("-", "--", ":", "-.")[drawn[representation] % 4])
        drawn[representation] += 1
    ax.set_xlabel("training step")
    ax.set_ylabel("validation rotation MAE [deg]")
    ax.set_title("Rotation MAE per representation (cf. RegNet Fig. 4)")
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.legend(fontsize="small")
    return fig


def varied_params(trials: Sequence[FrozenTrial]) -> list[str]:
    """The parameters that take more than one value among ``trials``: one they all share has no importance,
    though Optuna's evaluator gives it some (a seed in a 2-trial grid got 0.11)."""
    names = {k for t in trials for k in t.params}
    return sorted(n for n in names if len({repr(t.params.get(n)) for t in trials}) > 1)


def write_artifacts(study: optuna.Study, sweep: Sweep, client: mlflow.MlflowClient, parent_id: str,
                    out: Path) -> list[str]:
    """Plots and the trial table into ``out``, logged on the parent run; returns notes on what was skipped."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt
    import optuna.visualization.matplotlib as ovm

    notes: list[str] = []
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    # rc_context: Optuna's plots switch matplotlib to its own style, for them only
    with _quiet_experimental(), plt.rc_context():
        target = sweep.metric
        plots = {"optimization_history.png": lambda: ovm.plot_optimization_history(study, target_name=target)}
        varied = varied_params(complete)
        if len(complete) >= 2 and varied:
            plots["param_importances.png"] = lambda: ovm.plot_param_importances(study, params=varied,
                                                                                target_name=target)
        else:
            notes.append(f"param_importances.png skipped: needs 2 complete trials that differ in a parameter, the "
                         f"study has {len(complete)}" + (" that share every parameter" if len(complete) >= 2 else ""))
        for name, make in plots.items():
            try:
                ax = make()
            except (ValueError, RuntimeError) as err:  # e.g. zero variance among the trials
                notes.append(f"{name} skipped: {err}")
                continue
            ax.figure.savefig(out / name, dpi=120, bbox_inches="tight")
            plt.close(ax.figure)
    plot_rotation_mae(client, trials, sweep.space).savefig(out / "rotation_mae_vs_step.png", dpi=120)
    study.trials_dataframe().to_csv(out / "trials.csv", index=False)
    Path(out / "sweep.yaml").write_text(redact(sweep.text), encoding="utf-8")  # a storage URL may hold a password
    for path in sorted(out.iterdir()):
        client.log_artifact(parent_id, str(path))
    return notes


def failed_on_errors(study: optuna.Study, earlier: set[int] = frozenset()) -> list[optuna.trial.FrozenTrial]:
    """The trials run now (not in ``earlier``) that failed on an error of their own (their grid points are used
    up), said on stderr; those of earlier runs of the study are counted in one line."""
    failed = [t for t in study.get_trials(deepcopy=False, states=(TrialState.FAIL,)) if ERROR_ATTR in t.user_attrs]
    new = [t for t in failed if t.number not in earlier]
    if new:
        print(f"{program()} sweep: {len(new)} trial(s) failed on errors of their own; a resumed study does not run "
              "them again (tracebacks above, each run's error in its MLflow tag `error`):", file=sys.stderr)
        for t in new:
            print(f"  trial {t.number} {t.params}: {t.user_attrs[ERROR_ATTR]}", file=sys.stderr)
    if len(failed) > len(new):
        print(f"{program()} sweep: {len(failed) - len(new)} trial(s) of earlier runs of the study failed on errors of "
              "their own (not run again)", file=sys.stderr)
    return new


def summarize(study: optuna.Study, sweep: Sweep, client: mlflow.MlflowClient, parent_id: str) -> Counter:
    """Trial counts, the best trial and the artifacts on the parent run; a summary on stderr. → the trial
    counts by state (``complete``, ``pruned``, ``fail``, ...)."""
    trials = study.get_trials(deepcopy=False)
    counts = Counter("surplus" if t.user_attrs.get("surplus") else t.state.name.lower() for t in trials)
    for state in ("complete", "pruned", "fail"):
        client.log_metric(parent_id, f"trials_{state}", counts.get(state, 0))
    with tempfile.TemporaryDirectory() as tmp:
        notes = write_artifacts(study, sweep, client, parent_id, Path(tmp))
    for note in notes:
        print(f"{program()} sweep: {note}", file=sys.stderr)
    client.set_tag(parent_id, "artifacts.skipped", "; ".join(notes) or "none")
    # a dead worker of this machine's trial is failed before this summary; another machine's is failed by its
    # heartbeat (RDB storages) once its grace period is over
    running = (f", {counts['running']} running (a live worker's, or a dead worker's on another machine until its "
               "heartbeat's 3 minutes are up: run the command again then)") if counts.get("running") else ""
    print(f"{program()} sweep: study {study.study_name!r}: {counts.get('complete', 0)} complete, "
          f"{counts.get('pruned', 0)} pruned, {counts.get('fail', 0)} failed{running}", file=sys.stderr)
    if counts.get("complete"):
        best = study.best_trial
        client.log_metric(parent_id, f"best/{sweep.metric}", best.value)
        client.set_tag(parent_id, "best_trial", str(best.number))
        client.set_tag(parent_id, "best_run_id", best.user_attrs.get("mlflow_run_id", ""))
        client.set_tag(parent_id, "best_checkpoint", best.user_attrs.get("checkpoint", ""))
        print(f"{program()} sweep: best trial {best.number}: {sweep.metric} = {best.value:.4g} with {best.params}"
              f"\n  checkpoint {best.user_attrs.get('checkpoint', '-')}", file=sys.stderr)
    return counts


# ------------------------------------------------------------------------------------------------ CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} sweep",
        description="Run (or resume) an Optuna study described by a sweep file; each trial is a `regnet fit` "
                    "logged as an MLflow child run of the study's parent run.",
    )
    p.add_argument("--config", required=True, help="sweep file (sweeps/*.yaml)")
    p.add_argument("--storage", help=f"Optuna storage: a journal file (default: the sweep's, else "
                                     f"{DEFAULT_STORAGE}) or an RDB URL, e.g. postgresql://user:pw@host/db "
                                     f"for several machines")
    p.add_argument("--workers", type=int, default=1, help="worker processes on this machine (default 1)")
    p.add_argument("--n-trials", type=int,
                   help="finished trials the study should reach, earlier ones too (default: the sweep's)")
    p.add_argument("--study-name", help="Optuna study and MLflow experiment (default: the sweep's name)")
    p.add_argument("--tracking-uri", default=DEFAULT_TRACKING_URI,
                   help=f"MLflow tracking URI (default {DEFAULT_TRACKING_URI})")
    p.add_argument("--seed", type=int, help="sampler seed >= 0 (default: the sweep's); other workers and resumed "
                                            "runs draw theirs from it (give each machine its own)")
    p.add_argument("--parent-run-id", help=argparse.SUPPRESS)  # set for the workers --workers spawns
    p.add_argument("--worker-index", type=int, default=0, help=argparse.SUPPRESS)
    return p


def worker_seed(sweep: Sweep, seed: int | None, index: int, earlier: int) -> int | None:
    """The sampler seed of worker ``index`` joining a study that holds ``earlier`` trials: the seed itself
    (``seed``, else the sweep file's) for the first worker of a new study, else one drawn from
    ``SeedSequence([seed, index, earlier])``. A resumed study started its sampler over and repeated its first
    trials, and ``seed + index`` gave worker 1 of ``--seed 0`` the draws of worker 0 of ``--seed 1``."""
    base = seed if seed is not None else sweep.sampler_args.get("seed")
    if base is None or (index == 0 and earlier == 0):
        return base
    return int(np.random.SeedSequence([base, index, earlier]).generate_state(1)[0])


def gpu_shares(visible: Sequence[str], workers: int) -> list[str | None]:
    """Each worker's ``CUDA_VISIBLE_DEVICES`` among the GPU ids ``visible``: equal blocks when there are at
    least as many GPUs as workers (a remainder stays idle, so every trial trains on as many), else one GPU
    each, round robin; None (inherit) without GPUs."""
    if not visible:
        return [None] * workers
    if len(visible) < workers:
        return [visible[i % len(visible)] for i in range(workers)]
    k = len(visible) // workers
    return [",".join(visible[i * k:(i + 1) * k]) for i in range(workers)]


def _visible_gpus() -> list[str]:
    if "CUDA_VISIBLE_DEVICES" in os.environ:
        return [d.strip() for d in os.environ["CUDA_VISIBLE_DEVICES"].split(",") if d.strip()]
    return [str(i) for i in range(torch.cuda.device_count())]


# what the spawned workers get through their environment, not their command line, which every user of the
# machine can read (ps): both URLs may hold a password
_WORKER_ENV = {"storage": "REGNET_SWEEP_STORAGE", "tracking_uri": "REGNET_SWEEP_TRACKING_URI"}


def _spawn(argv: list[str], workers: int, parent_id: str, secrets: Mapping[str, str]) -> int:
    base = dict(os.environ) | {_WORKER_ENV[k]: v for k, v in secrets.items()}
    # N workers share the cores instead of each starting one thread per core
    base.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // workers)))
    procs = []
    for i, gpus in enumerate(gpu_shares(_visible_gpus(), workers)):
        env = dict(base)
        if gpus is not None:
            # the inherited set made every worker's first device (trainer.devices: 1) GPU 0
            env["CUDA_VISIBLE_DEVICES"] = gpus
            print(f"{program()} sweep: worker {i} on GPU {gpus}", file=sys.stderr)
        procs.append(subprocess.Popen([sys.executable, "-m", "regnet_pl", "sweep", *argv, "--workers", "1",
                                       "--parent-run-id", parent_id, "--worker-index", str(i)], env=env))
    try:
        codes = [p.wait() for p in procs]
    except KeyboardInterrupt:
        # the terminal's Ctrl-C reached the workers too: let them record their trials, then stop them
        for p in procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.terminate()
        raise
    failed = [i for i, c in enumerate(codes) if c != 0]
    if failed:
        print(f"{program()} sweep: worker(s) {failed} exited with {[codes[i] for i in failed]}", file=sys.stderr)
    return 1 if failed else 0


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.parent_run_id is not None:  # a worker spawned by --workers
        args.storage = os.environ.get(_WORKER_ENV["storage"], args.storage)
        args.tracking_uri = os.environ.get(_WORKER_ENV["tracking_uri"], args.tracking_uri)
    try:
        sweep = load_sweep(args.config)
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if args.n_trials is not None and args.n_trials < 1:
            raise ValueError(f"--n-trials must be >= 1, got {args.n_trials}")
        if args.seed is not None and not 0 <= args.seed < 2**32:
            raise ValueError(f"--seed must be in [0, 2**32), got {args.seed}")
        storage = args.storage or sweep.storage
        study_name = args.study_name or sweep.name
        if not re.fullmatch(STUDY_NAME, study_name):  # it names folders and goes into MLflow's filter strings
            raise ValueError(f"--study-name must be letters, digits, '_', '.', '-', got {study_name!r}")
        n_trials = args.n_trials or sweep.n_trials
        open_storage(storage, args.workers)  # refuses SQLite for several workers before anything runs
    except (ValueError, FileNotFoundError) as err:
        say_error("sweep", err, label="")
        return 2
    signal.signal(signal.SIGTERM, _raise_interrupt)  # so a terminated sweep records its trial as failed
    if args.parent_run_id is not None:  # a worker spawned by --workers
        try:
            run_worker(sweep, storage, study_name, n_trials, args.tracking_uri, args.parent_run_id, args.seed,
                       args.worker_index)
        except KeyboardInterrupt:
            return 130
        return 0

    try:
        # before the study is created in its storage: a bad URI found later leaves a study without a run
        check_tracking_uri(args.tracking_uri)
    except ValueError as err:
        say_error("sweep", err, label="")
        return 2
    client = mlflow.MlflowClient(args.tracking_uri)
    try:
        preflight(sweep, storage)
    except ValueError as err:
        say_error("sweep", err, label="")
        return 2
    store = open_storage(storage, args.workers)
    study, study_key = open_study(store, study_name, sweep.direction)
    stored = study.user_attrs.get("regnet.sweep")
    if stored is not None and (differs := sweep.differences(stored)):
        # the trials of two fit setups ranked in one study (and one Fig. 4) would compare what is not comparable
        print(f"{program()} sweep: {sweep.path}: study {study_name!r} in {redact(storage)} was created from a "
              f"different sweep ({', '.join(differs)}); resume it with the original files or start a new study "
              f"with --study-name", file=sys.stderr)
        return 2
    if study.direction.name.lower() != sweep.direction:
        print(f"{program()} sweep: {sweep.path}: objective.direction: study {study_name!r} already exists with "
              f"direction {study.direction.name.lower()}", file=sys.stderr)
        return 2
    if stored is None:
        # only once the study is this sweep's: a refused sweep's identity refused the study's own sweep after it
        study.set_user_attr("regnet.sweep", sweep.identity())

    fail_dead_trials(study, store, client)
    earlier = {t.number for t in study.get_trials(deepcopy=False)}  # this command's failures set its exit code
    parent_id = parent_run(client, experiment_id(client, study_name), study_name, study_key)
    client.update_run(parent_id, status="RUNNING")
    # a resumed study's parent run is tagged with the checkout and libraries that went on with it
    tags = {**sweep.describe(args.seed if sweep.sampler != "grid" else None), "sweep.storage": redact(storage),
            "sweep.n_trials": str(n_trials), **provenance_tags()}
    for key, value in tags.items():
        client.set_tag(parent_id, key, value)
    print(f"{program()} sweep: study {study_name!r} in {redact(storage)}, MLflow {redact(args.tracking_uri)} "
          f"experiment {study_name!r} (parent run {parent_id})", file=sys.stderr)

    status, code = "FINISHED", 0
    try:
        if args.workers == 1:
            run_worker(sweep, storage, study_name, n_trials, args.tracking_uri, parent_id, args.seed)
        else:
            argv_ = ["--config", args.config, "--study-name", study_name, "--n-trials", str(n_trials)]
            if args.seed is not None:
                argv_ += ["--seed", str(args.seed)]
            code = _spawn(argv_, args.workers, parent_id, {"storage": storage, "tracking_uri": args.tracking_uri})
            status = "FAILED" if code else status
    except KeyboardInterrupt:
        status, code = "KILLED", 130
        print(f"{program()} sweep: interrupted; run the same command again to resume study {study_name!r}",
              file=sys.stderr)
    except BaseException:
        status = "FAILED"
        raise
    finally:
        try:
            store = open_storage(storage, args.workers)
            study = optuna.load_study(study_name=study_name, storage=store)
            # a worker of this command killed mid-trial left it RUNNING: say it failed now, not "run again later"
            fail_dead_trials(study, store, client)
            counts = summarize(study, sweep, client, parent_id)
            own_errors = failed_on_errors(study, earlier)
            if code == 0 and counts.get("fail") and not (counts.get("complete") or counts.get("pruned")):
                # every trial failed (their tracebacks are above); pruned ones were stopped on purpose
                status, code = "FAILED", 1
            elif code == 0 and own_errors:
                # the study is done but incomplete: those points stay used up, and `sweep && evaluate` must not
                # go on as if the comparison held every one of them
                code = 1
        except BaseException:
            status = "FAILED"
            raise
        finally:
            client.set_terminated(parent_id, status)
    print(f"{program()} sweep: compare the trials of experiment {study_name!r}: {ui_hint(args.tracking_uri)}",
          file=sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
