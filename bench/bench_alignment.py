"""How far to trust the alignment check of ``regnet calibrate``: its verdict against the truth, on real frames.

    .venv/bin/python bench/bench_alignment.py                                  # the bench-accuracy cascade
    .venv/bin/python bench/bench_alignment.py --cascade runs/experts/offline.yaml --passes 4

On the KITTI raw sample (../shared/data/kitti_raw_sample, or --root / REGNET_KITTI_SAMPLE), whose own
calibration is the truth: for each range (the folder's own calibration, ±1° / ±0.1 m, ±5° / ±0.25 m,
±10° / ±0.25 m, ±20° / ±1.5 m), ``--passes`` random starts H_init = H_gt · φ, each run through
:func:`regnet_pl.calibrate.estimate` (the cascade on every frame, median-filtered) and
:func:`regnet_pl.calibrate.alignment_check` — exactly what ``regnet calibrate`` reports. Each pass records the
error before and after (geodesic angle, translation norm) and the verdict; the summary counts verdicts by
what really happened to rotation and translation. Controls without the cascade (:data:`CONTROLS`), through
the same check (:func:`regnet_pl.calibrate.compare_alignment`): starts and estimates drawn around the truth,
so the check is also measured on estimates a good cascade would give, and on small moves either way near it
(from ±1° / ±0.1 m to ±0.2° / ±2 cm, and back). Writes ``bench/results/alignment.json``. About a minute on
one core with the default cascade.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    DEFAULT_CASCADE,
    add_kitti_arguments,
    cascade_file_or_exit,
    kitti_drive_or_exit,
    machine_info,
    pose_error_of,
    write_result,
)

from regnet_pl.calibrate import alignment_check, compare_alignment, estimate, transform_from_params  # noqa: E402
from regnet_pl.cascade import Cascade  # noqa: E402
from regnet_pl.data.rig import open_source  # noqa: E402

RANGES = ((0.0, 0.0), (1.0, 0.1), (5.0, 0.25), (10.0, 0.25), (20.0, 1.5))  # degrees, metres per axis
# (name, start range, estimate range), per axis around the truth (degrees, metres): the check alone, on
# estimates a good cascade would give, and on small moves either way near the truth
CONTROLS = (
    ("±10° / ±0.25 m to ±0.5° / ±5 cm", (10.0, 0.25), (0.5, 0.05)),
    ("±1° / ±0.1 m to ±0.2° / ±2 cm", (1.0, 0.1), (0.2, 0.02)),
    ("±0.2° / ±2 cm to ±1° / ±0.1 m", (0.2, 0.02), (1.0, 0.1)),
    ("±0.2° / ±2 cm to ±0.5° / ±5 cm", (0.2, 0.02), (0.5, 0.05)),
)


def _uniform(rng: np.random.Generator, rot: float, trans: float) -> np.ndarray:
    return np.concatenate([rng.uniform(-rot, rot, 3), rng.uniform(-trans, trans, 3)])


def _case(name: str, T_init: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray, check: dict) -> dict:
    before, after = pose_error_of(T_init, T_gt), pose_error_of(T_est, T_gt)
    return {
        "case": name,
        "before": before,
        "after": after,
        "rotation_improved": after["angle_deg"] < before["angle_deg"],
        "translation_improved": after["translation_m"] < before["translation_m"],
        "verdict": check["verdict"],
        "change": check["change"],
        "frames": check["frames"],
        "estimate_higher_on": check["estimate_higher_on"],
        "score": {k: check[k] for k in ("initial", "estimate", "reference") if k in check},
    }


def _tally(cases: list[dict]) -> dict[str, dict[str, int]]:
    """verdict → what happened ('both improved', 'rotation only', 'translation only', 'neither') → count."""
    def outcome(c: dict) -> str:
        r, t = c["rotation_improved"], c["translation_improved"]
        return "both improved" if r and t else "rotation only" if r else "translation only" if t else "neither"
    counts: dict[str, Counter] = {}
    for c in cases:
        counts.setdefault(c["verdict"], Counter())[outcome(c)] += 1
    return {v: dict(n) for v, n in sorted(counts.items())}


def result_name(cascade: str) -> str:
    """``alignment`` for the reference cascade (what the README quotes); another cascade's counts go beside it,
    ``alignment_<its folder>`` (a demo's cascade wrote over the reference)."""
    if cascade == DEFAULT_CASCADE or Path(cascade).resolve() == (REPO / DEFAULT_CASCADE).resolve():
        return "alignment"
    return f"alignment_{Path(cascade).resolve().parent.name}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cascade", default=DEFAULT_CASCADE,
                        help="cascade file (default: the one `make bench-accuracy` trains; another one writes "
                        "bench/results/alignment_<its folder>.json, not the reference alignment.json)")
    add_kitti_arguments(parser, "alignment", 8, "random starts per range")
    args = parser.parse_args(argv)
    drive = kitti_drive_or_exit("bench_alignment", args.root)
    cascade_file_or_exit("bench_alignment", args.cascade)
    torch.set_num_threads(1)
    cascade = Cascade.from_yaml(args.cascade)
    source = open_source(drive, crop=cascade.crop)
    frames = [source[i] for i in range(len(source))]
    T_gt = np.asarray(source.T_cam_velo, np.float64)
    min_depth = cascade.experts[0].preprocessing.min_depth
    rng = np.random.default_rng(args.seed)

    runs: dict[str, list[dict]] = {}
    for rot, trans in RANGES:
        name = "own calibration" if rot == 0 else f"±{rot:g}° / ±{trans:g} m"
        for _ in range(1 if rot == 0 else args.passes):
            T_init = T_gt @ transform_from_params(_uniform(rng, rot, trans))
            run = estimate(cascade, source, T_init, list(range(len(source))), overlays=0, progress=False)
            check = alignment_check(run, source, T_gt, min_depth)
            case = _case(name, T_init, run.T_final, T_gt, check)
            runs.setdefault(name, []).append(case)
            print(f"{name:>16}: {case['before']['angle_deg']:6.2f}° / {100 * case['before']['translation_m']:5.1f} cm"
                  f" -> {case['after']['angle_deg']:5.2f}° / {100 * case['after']['translation_m']:5.1f} cm: "
                  f"{case['verdict']} ({100 * (case['change'] or 0):+.1f} %)", flush=True)
    controls: dict[str, list[dict]] = {}
    for name, start, end in CONTROLS:
        for _ in range(args.passes):
            T_init = T_gt @ transform_from_params(_uniform(rng, *start))
            T_est = T_gt @ transform_from_params(_uniform(rng, *end))
            check = compare_alignment(frames, {"initial": T_init, "estimate": T_est, "reference": T_gt}, min_depth)
            controls.setdefault(name, []).append(_case(name, T_init, T_est, T_gt, check))
        print(f"{name} (no cascade): {_tally(controls[name])}", flush=True)

    result = {
        "benchmark": "alignment",
        "machine": machine_info(),
        "cascade": args.cascade,
        "drive": str(drive),
        "frames": len(source),
        "passes": args.passes,
        "seed": args.seed,
        "cascade_runs": {name: {"tally": _tally(cases), "cases": cases} for name, cases in runs.items()},
        "controls": {name: {"tally": _tally(cases), "cases": cases} for name, cases in controls.items()},
    }
    path = write_result(result_name(args.cascade), result, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
