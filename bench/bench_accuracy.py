"""Accuracy under a fixed compute budget: train the five-expert cascade, evaluate it beside the baselines.

    .venv/bin/python bench/bench_accuracy.py                 # full budget (~1.5 h on 2 CPU cores)
    .venv/bin/python bench/bench_accuracy.py --budget 0.25   # a quarter of every expert's steps
    make bench-accuracy BUDGET=0.25

1. ``regnet demo``'s pipeline with ``conf/bench_accuracy.yaml`` (or ``--config``, e.g. the paper's recipe
   ``conf/bench_accuracy_paper.yaml``): synthetic drives (400 short ones and 10 long ones to train on,
   1 validation, 1 test), the five experts under the step budget given there
   (times ``--budget``), and the paper's protocol on the held-out test drive: ±20° / ±1.5 m
   (``synthetic_test_20deg_1.5m.csv``), 100 passes, median filter.
   Every cascade evaluation runs a second time with each frame's camera image swapped for another frame's
   (``regnet evaluate --swap-images``, :mod:`regnet_pl.ablation`): ``camera_dependence`` says per axis
   whether the error comes from matching the camera at all.
2. The same cascade under the ±10° / ±0.25 m protocol of later papers on the same drive, and both protocols
   on the real KITTI sample (../shared/data/kitti_raw_sample, --kitti-root or REGNET_KITTI_SAMPLE; 10 frames,
   trained on synthetic data only, so this measures the synthetic-to-real gap).
3. The classical baselines (``regnet evaluate --method edge|mi``) on the same drives and CSVs, at
   ±2° / ±0.2 m where they are meant to work and at ±20° / ±1.5 m where the paper says they fail; fewer
   passes (they take 0.3 s (edge) to 6 s (MI) per estimate on one core).

Every evaluation's full JSON goes to ``runs/bench_accuracy/eval/``; ``bench/results/accuracy.json`` keeps
the budget (steps, the measured training time, seeds), and per evaluation the initial and final mean /
median errors, single-shot and filtered, success rates and run times, beside the paper's 0.28° / 6 cm.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, kitti_sample_drive, machine_info, write_result  # noqa: E402

from regnet_pl.cascade import Cascade  # noqa: E402
from regnet_pl.demo import load_settings, run_demo, synthetic_sets  # noqa: E402
from regnet_pl.evaluation import evaluate, evaluate_baseline  # noqa: E402
from regnet_pl.protocol import AXES  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PERTURBATIONS = REPO / "conf" / "perturbations"
# the paper's 0.28° / 6 cm are means of the per-axis errors (roll, pitch, yaw 0.36°, 0.25°, 0.24°; x, y, z 7, 7,
# 4 cm), not the geodesic angle or the translation norm
PAPER = {"rotation_axis_mean_deg": 0.28, "translation_axis_mean_cm": 6.0,
         "per_axis": {"roll_deg": 0.36, "pitch_deg": 0.25, "yaw_deg": 0.24, "x_cm": 7, "y_cm": 7, "z_cm": 4},
         "source": "Schneider et al. 2017, KITTI 2011_09_30 drive 0028, ±20° / ±1.5 m, median filter"}
# (method, data, range, passes): baselines beside the cascade; MI is ~20× slower than edge
BASELINES = (("edge", "synthetic", "2deg_0.2m", 5), ("edge", "synthetic", "20deg_1.5m", 3),
             ("edge", "kitti", "2deg_0.2m", 10), ("edge", "kitti", "20deg_1.5m", 5),
             ("mi", "kitti", "2deg_0.2m", 2), ("mi", "kitti", "20deg_1.5m", 2))


def headline(results: dict[str, Any]) -> dict[str, Any]:
    """Initial and final-stage errors of one evaluation (mean / median angle in degrees, translation in cm)."""
    row: dict[str, Any] = {"passes": results["perturbations"]["passes"], "frames": results["data"]["frames"],
                           "stages": [s["name"] for s in results["stages"]], "time": results["time"]}
    for mode in ("single", "filtered"):
        first, last = results["stages"][0][mode], results["stages"][-1][mode]
        if last is None:
            continue
        row[mode] = {
            "initial": {"angle_deg_mean": first["angle_deg_mean"],
                        "translation_cm_mean": first["translation_m_mean"] * 100},
            "final": {"angle_deg_mean": last["angle_deg_mean"], "angle_deg_median": last["angle_deg_median"],
                      "translation_cm_mean": last["translation_m_mean"] * 100,
                      "translation_cm_median": last["translation_m_median"] * 100,
                      **paper_metrics(last),
                      **{k: v for k, v in last.items() if k.endswith("_mean") and k[:-5] in AXES},
                      **{k: v for k, v in last.items() if k.endswith("_bias")},
                      **{k: v for k, v in last.items() if k.startswith("success")}},
        }
    if results.get("image_swap"):
        # per-axis means with another frame's image / with the own image at the final stage; 1.0 = camera unused
        row["camera_dependence"] = {
            mode: {c: v["ratio"] for c, v in dep.items()}
            for mode, dep in results["image_swap"]["camera_dependence"].items() if dep is not None}
    if results.get("live_channels"):
        # per stage, the fraction of the RGB / depth stream's channels that fired on a frame; 0 = dead stream
        row["live_channels"] = {e["name"]: {"rgb": e["rgb"], "depth": e["depth"]} for e in results["live_channels"]}
    return row


def paper_metrics(stage: dict[str, float]) -> dict[str, float]:
    """The paper's error measures from one stage's per-axis means: the mean of the roll/pitch/yaw errors (°)
    and of the x/y/z errors (cm)."""
    return {"rotation_axis_mean_deg": stage["rotation_axis_mean_deg"],
            "translation_axis_mean_cm": 100 * stage["translation_axis_mean_m"]}


def _previous_training_time(path: Path, result: dict[str, Any]) -> float | None:
    """The training time in the earlier result at ``path`` when it is of the same config and steps (the run
    that trained the experts an ``--skip-training`` run evaluates again); None otherwise."""
    try:
        previous = json.loads(path.read_text())
        same = previous["config"] == result["config"] and previous["budget"]["steps"] == result["budget"]["steps"]
        return previous["budget"]["wall_s_synthetic_training_and_paper_protocol"] if same else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def training_seeds(experts_dir: Path, key: str = "seed_everything") -> dict[str, int | None]:
    """Expert name → the seed it trained with, from the ``config.yaml`` Lightning saved beside its checkpoints
    (a per-expert override can change it, so the settings alone do not say). ``key``: ``seed_everything`` (the
    weights' initialisation) or ``data.seed`` (the training decalibrations and sample order)."""
    seeds: dict[str, int | None] = {}
    for cfg in sorted(experts_dir.glob("*/config.yaml")):
        value = yaml.safe_load(cfg.read_text()) or {}
        for part in key.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        seeds[cfg.parent.name] = value if isinstance(value, int) and not isinstance(value, bool) else None
    return seeds


def result_name(config: Path, budget: float) -> str:
    """The stem of the result file: ``accuracy[_<variant>][_budget<b>]``, where a config other than
    ``conf/bench_accuracy.yaml`` (``bench_accuracy_<variant>.yaml``) names the variant, so that a variant's run
    never overwrites the reference run's record."""
    variant = config.stem.removeprefix("bench_accuracy").strip("_")
    name = f"accuracy_{variant}" if variant else "accuracy"
    return name if budget == 1.0 else f"{name}_budget{budget:g}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", type=Path, default=REPO / "conf" / "bench_accuracy.yaml")
    p.add_argument("--budget", type=float, default=1.0, help="fraction of every expert's steps (default 1)")
    p.add_argument("--passes", type=int, help="cascade evaluation passes (default: the config's, 100)")
    p.add_argument("--kitti-root", help="KITTI raw sample root (default ../shared/data/kitti_raw_sample)")
    p.add_argument("--no-baselines", action="store_true", help="skip the classical baselines")
    p.add_argument("--baseline-passes", type=int, help="at most this many passes per baseline (smoke runs)")
    p.add_argument("--out-dir", type=Path, help="experts and evaluations (default: the config's out_dir)")
    p.add_argument("--skip-training", action="store_true",
                   help="evaluate the cascade already in the config's out_dir (after an interrupted run); the "
                   "training time is kept from the earlier result of the same config and budget, if any")
    p.add_argument("--resume", action="store_true",
                   help="go on with an interrupted run of the same config and budget: finished experts are not "
                   "trained again, the interrupted one goes on from its last.ckpt (the training time is then "
                   "not recorded)")
    args = p.parse_args(argv)
    if not args.budget > 0:
        p.error("--budget must be > 0")
    os.chdir(REPO)  # the configs' paths are relative to the repo root
    settings = load_settings(args.config)
    if args.out_dir:
        settings["out_dir"] = str(args.out_dir)
    out_dir = Path(settings["out_dir"])
    eval_dir = out_dir / "eval"
    uri, experiment = settings["tracking_uri"], settings["experiment"]
    data_root = Path(settings["synthetic"]["out"])
    test_drives = [str(data_root / d) for d in settings["evaluate"]["data"]]
    passes = args.passes or settings["evaluate"].get("passes")
    steps = {k: round(v["trainer.max_steps"] * args.budget) for k, v in settings["experts"].items()}

    t0 = time.perf_counter()
    if not args.skip_training:
        run_demo(settings, steps_scale=args.budget, passes=passes, resume=args.resume)
    training_wall_s = time.perf_counter() - t0
    torch.set_num_threads(int(settings.get("torch_threads") or torch.get_num_threads()))

    cascade_file = out_dir / "offline.yaml"
    cascade = Cascade.from_yaml(cascade_file)
    kitti = kitti_sample_drive(args.kitti_root)
    data = {"synthetic": test_drives, **({"kitti": [str(kitti)]} if kitti else {})}
    evaluations: dict[str, Any] = {}
    tracking = {"tracking_uri": uri, "experiment": experiment, "progress": True}
    for name, drives in data.items():
        for rng in ("20deg_1.5m", "10deg_0.25m"):
            key = f"cascade/{name}/{rng}"
            print(f"\n== {key}", flush=True)
            res = evaluate(cascade, cascade_file, drives, PERTURBATIONS / f"{name}_test_{rng}.csv", passes=passes,
                           out=eval_dir / f"cascade_{name}_{rng}.json", run_name=key, swap_images=True,
                           **tracking)
            evaluations[key] = headline(res)
    if not args.no_baselines:
        for method, name, rng, n in BASELINES:
            if name not in data:
                continue
            n = min(n, args.baseline_passes or n)
            key = f"{method}/{name}/{rng}"
            print(f"\n== {key} ({n} passes)", flush=True)
            res = evaluate_baseline(method, data[name], PERTURBATIONS / f"{name}_test_{rng}.csv", passes=n,
                                    out=eval_dir / f"{method}_{name}_{rng}.json", run_name=key, **tracking)
            evaluations[key] = headline(res)

    paper_row = evaluations["cascade/synthetic/20deg_1.5m"]["filtered"]["final"]
    result = {
        "machine": machine_info(),
        "config": str(args.config.resolve()),
        "budget": {"fraction": args.budget, "steps": steps, "total_steps": sum(steps.values()),
                   "wall_s_synthetic_training_and_paper_protocol":
                       None if args.skip_training or args.resume else training_wall_s,
                   "evaluated_again_without_training": args.skip_training,
                   "resumed": args.resume,
                   "seeds": {"synthetic": [x["seed"] for x in synthetic_sets(settings["synthetic"])],
                             "training": training_seeds(out_dir / "experts"),
                             "draws": training_seeds(out_dir / "experts", "data.seed"),
                             "perturbations": "conf/perturbations/README.md"}},
        "data": data,
        "paper": PAPER,
        "target_met": paper_row["rotation_axis_mean_deg"] <= PAPER["rotation_axis_mean_deg"]
        and paper_row["translation_axis_mean_cm"] <= PAPER["translation_axis_mean_cm"],
        "evaluations": evaluations,
        "wall_s": time.perf_counter() - t0,
    }
    name = result_name(args.config, args.budget)
    if args.skip_training:
        result["budget"]["wall_s_synthetic_training_and_paper_protocol"] = _previous_training_time(
            RESULTS / f"{name}.json", result)
    path = write_result(name, result)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
