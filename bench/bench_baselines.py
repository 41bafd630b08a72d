"""Classical baselines benchmark: errors and run times of edge alignment and mutual information, on one core.

    .venv/bin/python bench/bench_baselines.py            # writes bench/results/baselines.json (~5 min)
    .venv/bin/python bench/bench_baselines.py --quick    # one pass per case, writes baselines_quick.json

Cases: each method (``edge``: Levinson & Thrun 2013; ``mi``: Pandey et al. 2015; default settings, as
``regnet evaluate`` runs them) × data (a few frames of one synthetic drive, generated here, and the real
KITTI sample: ../shared/data/kitti_raw_sample, --kitti-root or REGNET_KITTI_SAMPLE) × range: the first rows
of the shipped perturbation CSVs ``conf/perturbations/<data>_test_{2deg_0.2m,20deg_1.5m}.csv``
(``H_init = H_gt · φ``), ±2° / ±0.2 m where the methods are meant to work and ±20° / ±1.5 m where
the RegNet paper says they fail. Each estimate uses all frames of the case jointly (one calibration per
pass), as the methods are meant to be run. Plus ``refine``: the edge method as a last stage after a
learned cascade, started from small residuals (±0.5° / ±5 cm, ``fixed_decalibrations`` seed 0) with
``REFINE_SEARCH``, once over all frames and once per frame.

Reported per case: initial and final errors (geodesic angle, translation norm, per axis; mean and
median over the passes), the success rates of ``regnet evaluate`` (< 1° and < 2.5 cm; < 2° and < 5 cm),
seconds and objective evaluations per estimate. Pinned to one core, torch and OpenCV single-threaded.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import kitti_sample_root, machine_info, use_one_core, write_result  # noqa: E402

from regnet_pl import baselines  # noqa: E402
from regnet_pl.data.decalibration import fixed_decalibrations, read_perturbations  # noqa: E402
from regnet_pl.data.kitti import KittiRawDrive  # noqa: E402
from regnet_pl.data.rig import open_source  # noqa: E402
from regnet_pl.data.synthetic import generate  # noqa: E402
from regnet_pl.geometry import pose_error  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PERTURBATIONS = REPO / "conf" / "perturbations"
RANGES = ("2deg_0.2m", "20deg_1.5m")
AXES = ("roll_deg", "pitch_deg", "yaw_deg", "x_m", "y_m", "z_m")
SUCCESS = (("success_1deg_2.5cm", 1.0, 0.025), ("success_2deg_5cm", 2.0, 0.05))
SYNTHETIC_SEED = 11


def errors(T: torch.Tensor, T_gt: torch.Tensor) -> dict[str, float]:
    e = pose_error(T, T_gt)
    return {k: float(e[k]) for k in ("angle_deg", "translation_m", *AXES)}


def summarize(passes: list[dict]) -> dict:
    out: dict[str, float] = {}
    for when in ("initial", "final"):
        for key in ("angle_deg", "translation_m", *AXES):
            values = [p[when][key] for p in passes]
            out[f"{when}_{key}_mean"] = statistics.fmean(values)
            out[f"{when}_{key}_median"] = statistics.median(values)
        for name, angle, translation in SUCCESS:
            ok = [p[when]["angle_deg"] < angle and p[when]["translation_m"] < translation for p in passes]
            out[f"{when}_{name}"] = sum(ok) / len(ok)
    out["seconds_mean"] = statistics.fmean(p["seconds"] for p in passes)
    out["n_evals_mean"] = statistics.fmean(p["n_evals"] for p in passes)
    return out


def record(i: int, T_init: torch.Tensor, T_hat: torch.Tensor, T_gt: torch.Tensor, seconds: float,
           result: baselines.BaselineResult, **extra: int) -> dict:
    return {"row": i, **extra, "initial": errors(T_init, T_gt), "final": errors(T_hat, T_gt),
            "seconds": seconds, "n_evals": result.n_evals, "score_init": result.score_init,
            "score": result.score}


def run_case(method: str, prepared: list, T_gt: torch.Tensor, phis: torch.Tensor,
             search: baselines.SearchConfig, per_frame: bool = False) -> list[dict]:
    """One entry per pass (all frames jointly) or, with ``per_frame``, per pass and frame."""
    passes = []
    for i, phi in enumerate(phis):
        T_init = T_gt @ phi
        if per_frame:
            t0 = time.perf_counter()
            T_inits = T_init.expand(len(prepared), 4, 4)
            T_hat, results = baselines.estimate_per_frame(method, prepared, T_inits, search)
            seconds = (time.perf_counter() - t0) / len(prepared)
            passes += [record(i, T_init, T_hat[k], T_gt, seconds, r, frame=k) for k, r in enumerate(results)]
            continue
        r = baselines.estimate(method, prepared, T_init, search)
        passes.append(record(i, T_init, torch.from_numpy(r.T_hat), T_gt, r.seconds, r))
        first, last = passes[-1]["initial"], passes[-1]["final"]
        print(f"    row {i}: {first['angle_deg']:.2f}° {first['translation_m']:.3f} m → "
              f"{last['angle_deg']:.2f}° {last['translation_m']:.3f} m  ({r.seconds:.1f} s, "
              f"{r.n_evals} evals)", flush=True)
    return passes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="one pass per case; writes baselines_quick.json")
    parser.add_argument("--passes", type=int, default=4, help="perturbation rows at ±2°/0.2 m (default 4)")
    parser.add_argument("--passes-wide", type=int, default=2, help="rows at ±20°/1.5 m (default 2)")
    parser.add_argument("--synthetic-frames", type=int, default=4)
    parser.add_argument("--methods", default="edge,mi")
    parser.add_argument("--kitti-root", default=None)
    args = parser.parse_args(argv)
    passes = {"2deg_0.2m": args.passes, "20deg_1.5m": args.passes_wide}
    if args.quick:
        passes = dict.fromkeys(passes, 1)
    methods = args.methods.split(",")
    for m in methods:
        if m not in baselines.METHODS:
            parser.error(f"--methods: unknown method {m!r}; expected some of {sorted(baselines.METHODS)}")
    cpu = use_one_core()
    t_start = time.perf_counter()
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = generate(tmp, drives=1, frames=args.synthetic_frames, seed=SYNTHETIC_SEED, progress=False)[0]
        source = open_source(folder)
        datasets = {"synthetic": [source[i] for i in range(len(source))]}
    root = kitti_sample_root(args.kitti_root)
    if root is None:
        print("bench_baselines: real KITTI sample not found; synthetic only", file=sys.stderr)
    else:
        datasets["kitti"] = list(KittiRawDrive(root, "2011_09_26", "unknown"))
    for data, frames in datasets.items():
        T_gt = torch.from_numpy(frames[0].T_cam_velo)
        for method in methods:
            t0 = time.perf_counter()
            prepared = baselines.prepare(method, frames)
            prepare_s = time.perf_counter() - t0
            for rng in RANGES:
                phis = read_perturbations(PERTURBATIONS / f"{data}_test_{rng}.csv")[:passes[rng]]
                print(f"{data} {method} {rng} ({len(frames)} frames jointly)", flush=True)
                result = run_case(method, prepared, T_gt, phis, baselines.METHODS[method].SEARCH)
                cases.append({"data": data, "method": method, "range": rng, "mode": "joint",
                              "frames": len(frames), "prepare_seconds": prepare_s,
                              "summary": summarize(result), "passes": result})
            if method == "edge":
                phis = fixed_decalibrations(passes["2deg_0.2m"], 0.5, 0.05, seed=0)
                for per_frame in (False, True):
                    mode = "per_frame" if per_frame else "joint"
                    print(f"{data} edge refine ±0.5°/±5 cm ({mode})", flush=True)
                    result = run_case("edge", prepared, T_gt, phis, baselines.REFINE_SEARCH, per_frame)
                    cases.append({"data": data, "method": "edge", "range": "refine_0.5deg_0.05m",
                                  "mode": mode, "frames": len(frames), "prepare_seconds": prepare_s,
                                  "summary": summarize(result), "passes": result})

    print(f"\n{'data':10} {'method':6} {'range':20} {'mode':9} {'angle° init→final (mean)':>27} "
          f"{'transl. m init→final':>24} {'<2°&<5cm':>9} {'s/est.':>7}")
    for c in cases:
        s = c["summary"]
        print(f"{c['data']:10} {c['method']:6} {c['range']:20} {c['mode']:9} "
              f"{s['initial_angle_deg_mean']:12.2f} → {s['final_angle_deg_mean']:<12.2f}"
              f"{s['initial_translation_m_mean']:11.3f} → {s['final_translation_m_mean']:<10.3f}"
              f"{s['final_success_2deg_5cm']:9.0%} {s['seconds_mean']:7.1f}")
    path = write_result("baselines", {
        "machine": machine_info(), "pinned_cpu": cpu, "wall_seconds": time.perf_counter() - t_start,
        "config": {"passes": passes, "synthetic_frames": args.synthetic_frames,
                   "synthetic_seed": SYNTHETIC_SEED, "kitti_root": str(root) if root else None,
                   "search": {m: vars(baselines.METHODS[m].SEARCH) for m in methods},
                   "refine_search": vars(baselines.REFINE_SEARCH)},
        "cases": cases,
    }, quick=args.quick)
    print(f"wrote {path} ({time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
