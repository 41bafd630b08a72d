"""``regnet demo`` (``make demo``): the whole method on the embedded synthetic data, on a CPU, in minutes.

1. generates the synthetic drives (:func:`regnet_pl.data.synthetic.generate`; drives already there are kept);
2. trains the five experts with :func:`regnet_pl.experts.train_experts` (short CPU schedule);
3. evaluates the offline cascade with the paper's protocol (:func:`regnet_pl.evaluation.evaluate`) on the
   held-out test drive and prints the table: the error before the cascade and after every stage;
4. logs everything to MLflow — one ``demo`` parent run with the expert trainings and the evaluation as
   children — and says how to open it (``make ui``).

Settings come from ``conf/demo.yaml`` (keys documented there); a few can be overridden on the command line.
"""

from __future__ import annotations

import argparse
import inspect
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from regnet_pl.cascade import Cascade, CascadeError
from regnet_pl.data.datamodule import CalibrationDataModule
from regnet_pl.data.decalibration import read_perturbations
from regnet_pl.data.files import load_yaml
from regnet_pl.data.frame import DataError
from regnet_pl.exits import interrupted, program, say_error
from regnet_pl.filtering import METHODS
from regnet_pl.tracking import DEFAULT_TRACKING_URI, check_tracking_uri, new_run, redact, ui_hint

DEFAULT_CONFIG = Path("conf/demo.yaml")
_KEYS = {"synthetic", "fit_configs", "experts", "warm_start", "fine_tune_from", "out_dir", "evaluate",
         "tracking_uri", "experiment", "torch_threads"}
_EVAL_KEYS = {"data", "perturbations", "passes", "filter", "batch_size"}
_SET_KEYS = {"drives", "frames", "seed", "date", "rig", "lidar", "traffic", "lidar_height_m"}


def _read_settings(path: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """One settings file as a mapping, with the file named in its ``extends`` (a path relative to the working
    directory, as ``fit_configs`` are) underneath: mappings merge key by key at every level (so an expert's
    overrides add to the base file's), anything else replaces the base's value."""
    if not path.is_file():
        raise ValueError(f"{path}: demo settings not found" + (f" (extended by {chain[-1]})" if chain else ""))
    if path.resolve() in chain:
        raise ValueError(f"{path}: extends itself through {' → '.join(str(p) for p in chain)}")
    data = load_yaml(path) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of settings")
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ValueError(f"{path}: extends must be one settings file, got {base!r}")
    return _merge(_read_settings(Path(base), (*chain, path.resolve())), data)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        both = isinstance(value, dict) and isinstance(base.get(key), dict)
        out[key] = _merge(base[key], value) if both else value
    return out


def load_settings(path: Path) -> dict[str, Any]:
    """``conf/demo.yaml``-style settings; a ValueError names the file and the key that is wrong."""
    data = _read_settings(path)
    for key, allowed in (("", _KEYS), ("evaluate.", _EVAL_KEYS)):
        section = data if not key else data.get("evaluate") or {}
        unknown = set(section) - allowed
        if unknown:
            raise ValueError(f"{path}: unknown key(s) {', '.join(key + k for k in sorted(unknown))}")
    missing = [k for k in ("synthetic", "fit_configs", "experts", "out_dir", "evaluate") if k not in data]
    if missing:
        raise ValueError(f"{path}: missing key(s) {', '.join(missing)}")
    if not isinstance(data["synthetic"], dict) or "out" not in data["synthetic"]:
        raise ValueError(f"{path}: synthetic must be a mapping with out (the data folder) and generate arguments")
    try:
        synthetic_sets(data["synthetic"])
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    if not isinstance(data["experts"], dict) or not all(v is None or isinstance(v, dict)
                                                        for v in data["experts"].values()):
        raise ValueError(f"{path}: experts must map expert names (e1 … e5) to their fit overrides")
    _check_types(path, data)
    return data


def _is_int(value: Any, low: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def _check_types(path: Path, data: dict[str, Any]) -> None:
    """Types and ranges of the settings, so that a wrong one fails here and not after the training."""
    ev = data["evaluate"]
    checks = [
        ("fit_configs", isinstance(data["fit_configs"], list) and data["fit_configs"]
         and all(isinstance(c, str) for c in data["fit_configs"]), "a non-empty list of config files"),
        ("warm_start", isinstance(data.get("warm_start", False), bool), "true or false (unquoted)"),
        ("fine_tune_from", data.get("fine_tune_from") is None or isinstance(data["fine_tune_from"], str),
         "a folder of experts (an earlier run's out_dir/experts) or null"),
        ("torch_threads", data.get("torch_threads") is None or _is_int(data["torch_threads"], 1),
         "an integer >= 1 or null"),
        ("out_dir", isinstance(data["out_dir"], str), "a folder"),
        ("evaluate", isinstance(ev, dict), "a mapping"),
    ]
    if isinstance(ev, dict):
        checks += [
            ("evaluate.data", isinstance(ev.get("data"), list) and ev["data"]
             and all(isinstance(d, str) for d in ev["data"]), "a non-empty list of drives (relative to "
             "synthetic.out)"),
            ("evaluate.perturbations", isinstance(ev.get("perturbations"), str), "a perturbation CSV file"),
            ("evaluate.passes", ev.get("passes") is None or _is_int(ev["passes"], 1), "an integer >= 1 or null"),
            ("evaluate.filter", ev.get("filter", "median") in (*METHODS, "none", None),
             f"one of {', '.join((*METHODS, 'none'))} (or null)"),
            ("evaluate.batch_size", _is_int(ev.get("batch_size", 16), 1), "an integer >= 1"),
        ]
    for key, ok, what in checks:
        if not ok:
            value = data.get(key) if "." not in key else ev.get(key.split(".", 1)[1])
            raise ValueError(f"{path}: {key} must be {what}, got {value!r}")
    for c in data["fit_configs"]:
        if not Path(c).is_file():
            raise ValueError(f"{path}: fit_configs: {c} not found")
    _check_training_root(path, data)
    if not Path(ev["perturbations"]).is_file():
        raise ValueError(f"{path}: evaluate.perturbations: {ev['perturbations']} not found")


def _check_training_root(path: Path, data: dict[str, Any]) -> None:
    """Refuse settings whose experts would train on another folder than the drives ``synthetic.out`` generates:
    ``data.root`` comes from the fit configs (or an expert's override), so changing ``out`` alone trained on the
    old drives and evaluated on the new ones (conf/demo_example_720p.yaml, before it had its data config)."""
    root = inspect.signature(CalibrationDataModule).parameters["root"].default
    where = "CalibrationDataModule's default"
    for c in data["fit_configs"]:
        try:
            config = load_yaml(c) or {}
        except DataError as err:
            raise ValueError(f"{path}: fit_configs: {err}") from None
        section = config.get("data") if isinstance(config, dict) else None
        if isinstance(section, dict) and "root" in section:
            root, where = section["root"], c
    out = data["synthetic"]["out"]
    for name, values in data["experts"].items():
        values = values if isinstance(values, dict) else {}
        nested = values.get("data") if isinstance(values.get("data"), dict) else {}
        override = values.get("data.root", nested.get("root"))
        value = root if override is None else override
        if os.path.abspath(str(value)) == os.path.abspath(str(out)):  # both resolve against the working directory
            continue
        if override is None:
            fix = f"add a config with data: {{root: {out}}} to fit_configs (like conf/bench_finetune_traffic_data.yaml)"
            source = where
        else:
            fix, source = f"set experts: {name}: data.root to {out}, or leave it out", f"experts: {name}"
        raise ValueError(f"{path}: expert {name} would train on data.root {value} ({source}), not on the drives "
                         f"synthetic.out writes ({out}); {fix}")


def synthetic_sets(synthetic: dict[str, Any]) -> list[dict[str, Any]]:
    """The ``synthetic`` section → one :func:`~regnet_pl.data.synthetic.generate` argument dict per drive set.

    ``out`` and ``workers`` are shared; ``sets`` (optional) lists sets that differ in ``drives``, ``frames``,
    ``seed`` and ``date``, e.g. long drives for validation and testing beside many short ones for training
    (see conf/bench_accuracy_paper.yaml). Without ``sets`` the section itself is the one set.
    """
    shared = {k: v for k, v in synthetic.items() if k not in ("out", "sets")}
    unknown = set(shared) - _SET_KEYS - {"workers"}
    if unknown:
        raise ValueError(f"synthetic: unknown key(s) {', '.join(sorted(unknown))}; it takes out, workers, sets "
                         f"and {', '.join(sorted(_SET_KEYS))}")
    sets = synthetic.get("sets")
    if sets is None:
        return [shared]
    if not isinstance(sets, list) or not sets or not all(isinstance(x, dict) for x in sets):
        raise ValueError("synthetic.sets must be a non-empty list of mappings (drives, frames, seed, date)")
    for x in sets:
        unknown = set(x) - _SET_KEYS
        if unknown:
            raise ValueError(f"synthetic.sets: unknown key(s) {', '.join(sorted(unknown))}; a set has "
                             f"{', '.join(sorted(_SET_KEYS))}")
        if isinstance(x.get("date"), int):
            raise ValueError(f"synthetic.sets: date {x['date']} is a number (YAML reads an unquoted "
                             f"2011_09_28 as the integer 20110928); quote it: date: \"2011_09_28\"")
    dates = [x.get("date", "2011_09_26") for x in sets]
    if len(set(dates)) != len(dates):
        # drives are numbered per date folder, so two sets in one date would overwrite each other's drives
        raise ValueError(f"synthetic.sets: each set needs its own date folder, got dates {dates}")
    return [{**shared, **x} for x in sets]


def _overrides(values: dict[str, Any] | None) -> list[str]:
    """``{"trainer.max_steps": 500}`` → ``["--trainer.max_steps=500"]``."""
    return [f"--{k}={v}" for k, v in (values or {}).items()]


def run_demo(settings: dict[str, Any], steps_scale: float = 1.0, passes: int | None = None,
             tracking_uri: str | None = None, experiment: str | None = None, strict: bool = False,
             resume: bool = False) -> int:
    """Run the demo; → 0, or 1 with ``strict`` when the mean error did not fall at every stage.

    ``resume``: go on with an interrupted demo of the same settings (:func:`regnet_pl.experts.train_experts`).
    """
    from mlflow import MlflowClient

    from regnet_pl.data.synthetic import generate
    from regnet_pl.evaluation import evaluate
    from regnet_pl.experts import earlier_parent, expert_configs, train_experts
    from regnet_pl.protocol import falls_stage_by_stage

    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    if settings.get("torch_threads"):
        # One intra-op thread per process: with data loading in a worker process the two processes fill two
        # cores, and small tensor ops do not stall on oversubscribed OpenMP threads (on a shared machine a
        # 2-thread training ran 3-8x slower than a 1-thread one, see conf/demo.yaml).
        torch.set_num_threads(int(settings["torch_threads"]))
    uri = tracking_uri or settings.get("tracking_uri", DEFAULT_TRACKING_URI)
    exp_name = experiment or settings.get("experiment", "regnet-demo")
    check_tracking_uri(uri)  # before the drives are made, not after
    out_dir = Path(settings["out_dir"])

    data_dir = Path(settings["synthetic"]["out"])
    for args in synthetic_sets(settings["synthetic"]):
        print(f"[1/3] synthetic drives → {data_dir} ({args})", flush=True)
        generate(data_dir, progress=True, **args)
    timings["synthetic_s"] = time.perf_counter() - t0

    client = MlflowClient(uri)
    # a resumed demo logs on in the interrupted one's run, which would otherwise stay RUNNING beside a new one
    parent = earlier_parent(client, out_dir / "experts", list(expert_configs()), "demo") if resume else None
    if parent is not None:
        client.update_run(parent, status="RUNNING")
    else:
        parent = new_run(client, exp_name, "demo", {"regnet.kind": "demo"})
    status = "FAILED"
    try:
        all_experts = expert_configs()
        per_expert: dict[str, list[str]] = {}
        for token, values in settings["experts"].items():
            names = [n for n in all_experts if n == token or n.split("_")[0] == token]
            if not names:
                raise ValueError(f"demo settings: experts: no expert {token!r}; known: "
                                 f"{', '.join(all_experts)}")
            values = dict(values or {})
            if steps_scale != 1.0 and "trainer.max_steps" in values:
                values["trainer.max_steps"] = max(1, round(values["trainer.max_steps"] * steps_scale))
            per_expert[names[0]] = _overrides(values)
        only = ",".join(per_expert)
        print(f"[2/3] training {len(per_expert)} experts ({only})", flush=True)
        t1 = time.perf_counter()
        train_experts([Path(c) for c in settings["fit_configs"]], out_dir / "experts", only=only,
                      cascade_dir=out_dir, tracking_uri=uri, experiment=exp_name, parent_run_id=parent,
                      per_expert_overrides=per_expert, warm_start=bool(settings.get("warm_start", False)),
                      fine_tune_from=settings.get("fine_tune_from"), resume=resume)
        timings["training_s"] = time.perf_counter() - t1

        ev = settings["evaluate"]
        print("[3/3] evaluating the offline cascade with the paper's protocol", flush=True)
        t2 = time.perf_counter()
        cascade_file = out_dir / "offline.yaml"
        cascade = Cascade.from_yaml(cascade_file)
        filter_method = ev.get("filter", "median")
        results = evaluate(cascade, cascade_file, [str(data_dir / d) for d in ev["data"]],
                           Path(ev["perturbations"]), passes=ev.get("passes") if passes is None else passes,
                           filter_method=None if filter_method == "none" else filter_method,
                           batch_size=ev.get("batch_size", 16), out=out_dir / "results.json",
                           tracking_uri=uri, experiment=exp_name, run_name="evaluate offline",
                           parent_run_id=parent)
        timings["evaluation_s"] = time.perf_counter() - t2
        timings["total_s"] = time.perf_counter() - t0
        for key, value in timings.items():
            client.log_metric(parent, f"demo/{key}", value)
        status = "FINISHED"
    finally:
        client.set_terminated(parent, status)

    print(f"\ntime: {timings['total_s'] / 60:.1f} min (synthetic data {timings['synthetic_s']:.0f} s, "
          f"training {timings['training_s']:.0f} s, evaluation {timings['evaluation_s']:.0f} s)")
    verdicts = {}
    for mode in ("single", "filtered"):
        if results["stages"][0][mode] is not None:
            verdicts[mode] = falls_stage_by_stage(results["stages"], mode)
    ok = True
    for mode, problems in verdicts.items():
        label = "single-shot" if mode == "single" else "filtered"
        if problems:
            ok = False
            print(f"{label}: the mean error did NOT fall at every stage: {'; '.join(problems)}")
        else:
            print(f"{label}: the mean angle and translation errors fall at every stage "
                  f"({len(results['stages']) - 1} stages)")
    print(f"results: {out_dir / 'results.json'} (plots in {out_dir / 'results_plots'})")
    print(f"MLflow: experiment {exp_name!r} in {redact(uri)}; {ui_hint(uri)}")
    return 1 if strict and not ok else 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{program()} demo",
        description="Generate synthetic drives, train the five experts briefly on the CPU, evaluate the "
        "cascade with the paper's protocol, log everything to MLflow and print the per-stage table.")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG,
                   help=f"demo settings (default {DEFAULT_CONFIG})")
    p.add_argument("--steps-scale", type=float, default=1.0,
                   help="multiply every expert's trainer.max_steps (e.g. 0.1 for a smoke run)")
    p.add_argument("--passes", type=int, help="evaluation passes (default from the settings)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (default from the settings)")
    p.add_argument("--experiment", help="MLflow experiment (default from the settings)")
    p.add_argument("--resume", action="store_true",
                   help="go on with an interrupted demo of the same settings: experts that finished are not "
                   "trained again, the interrupted one goes on from its last.ckpt")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when the mean angle or translation error does not fall at every stage")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not 0 < args.steps_scale < math.inf:
        print(f"{program()} demo: error: --steps-scale must be a number > 0, got {args.steps_scale}", file=sys.stderr)
        return 2
    try:
        settings = load_settings(args.config)
        if args.passes is not None:  # now, not after the experts have trained for a quarter of an hour
            rows = len(read_perturbations(settings["evaluate"]["perturbations"]))
            if not 1 <= args.passes <= rows:
                raise ValueError(f"--passes must be between 1 and the {rows} rows of "
                                 f"{settings['evaluate']['perturbations']}, got {args.passes}")
        return run_demo(settings, args.steps_scale, args.passes, args.tracking_uri, args.experiment, args.strict,
                        args.resume)
    except (CascadeError, DataError, ValueError, FileNotFoundError) as err:
        say_error("demo", err)
        return 2
    except SystemExit as exit_:
        if not interrupted(exit_):
            raise
        return _interrupted()
    except KeyboardInterrupt:
        return _interrupted()


def _interrupted() -> int:
    print(f"{program()} demo: interrupted; the same command with --resume (make demo DEMO_ARGS=--resume) goes on "
          "where it stopped", file=sys.stderr)
    return 130
