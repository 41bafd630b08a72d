"""Cascade benchmark: the offline cascade (5 experts with re-projection) per frame against 5 × one forward.

    .venv/bin/python bench/bench_cascade.py            # writes bench/results/cascade.json
    .venv/bin/python bench/bench_cascade.py --quick    # few repeats (a smoke run), writes cascade_quick.json

On a real KITTI raw frame (../shared/data/kitti_raw_sample, or --root / REGNET_KITTI_SAMPLE), with five
untrained experts built in memory (the ranges of conf/experts/; weights do not change the time):

* ``cascade``: :meth:`regnet_pl.cascade.Cascade.run_prepared` — per stage one batched projection with the
  current estimate, densify, forward, and the update Ĥ ← Ĥ·φ̂⁻¹;
* ``forwards``: the five experts' ``predict_phi`` alone on fixed inputs (what the cascade would cost
  without re-projecting);
* ``prepare``: the once-per-frame part (image resize, point padding, moving to the device), reported
  separately: the evaluation protocol pays it once per frame for all passes.

Re-projection overhead = cascade / forwards − 1 (goal < 10 %). Timed interleaved (a, b, a, b, …) in one
process, so the ratio is robust to the load of a shared machine. Sizes: the paper's network at the full
1242×375 (width 1, scale 1), and ``conf/cpu_small.yaml`` (370×1224 crop, scale 0.25, width 0.25), at
batch 1 and batch 8.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import kitti_sample_drive, machine_info, summary, time_interleaved, write_result  # noqa: E402

from regnet_pl.cascade import Cascade, Expert, Preprocessing  # noqa: E402
from regnet_pl.data.rig import open_source  # noqa: E402
from regnet_pl.models.regnet import RegNet  # noqa: E402

RANGES = ((20.0, 1.5), (10.0, 1.0), (5.0, 0.5), (2.0, 0.2), (1.0, 0.1))
CONFIGS = {
    "paper_1242x375": {"crop": None, "scale": 1.0, "densify_kernel": 5, "width": 1.0, "batches": (1,)},
    "cpu_small_306x92": {"crop": (370, 1224), "scale": 0.25, "densify_kernel": 3, "width": 0.25,
                         "batches": (1, 8)},
}


def build(config: dict, image_size: tuple[int, int]) -> Cascade:
    prep = Preprocessing(config["crop"], config["scale"], config["densify_kernel"], min_depth=1.0)
    size = prep.network_size(config["crop"] or image_size)
    experts = []
    for rot, trans in RANGES:
        model = RegNet(max_rotation_deg=rot, max_translation_m=trans, input_size=size, width=config["width"])
        experts.append(Expert.from_model(model.eval(), prep))
    return Cascade(experts)


def bench_batch(cascade: Cascade, frames: list, repeats: int, warmup: int) -> dict:
    """Interleaved timings of cascade / five forwards / prepare on one batch of frames."""
    batch = len(frames)
    prepared = cascade.prepare_frames(frames)
    T_init = torch.from_numpy(np.stack([f.T_cam_velo for f in frames]))
    # the forward-only reference gets what the first stage sees (dense convolutions: values do not matter)
    first = cascade.experts[0]
    image = prepared.images[first.preprocessing.scale]
    depth = torch.zeros(batch, 1, *first.input_size)

    @torch.inference_mode()
    def forwards() -> None:
        for e in cascade.experts:
            e.model.predict_phi(image, depth)

    times = time_interleaved({
        "cascade": lambda: cascade.run_prepared(prepared, T_init),
        "forwards": forwards,
        "prepare": lambda: cascade.prepare_frames(frames),
    }, repeats=repeats, warmup=warmup)
    stats = {k: summary(v) for k, v in times.items()}
    ratio = stats["cascade"]["median_ms"] / stats["forwards"]["median_ms"]
    return {
        **stats,
        "cascade_ms_per_frame": stats["cascade"]["median_ms"] / batch,
        "forward_ms_per_frame_per_expert": stats["forwards"]["median_ms"] / batch / len(cascade),
        "prepare_ms_per_frame": stats["prepare"]["median_ms"] / batch,
        "reprojection_overhead": ratio - 1.0,
    }


def bench_config(name: str, config: dict, drive: Path, repeats: int, warmup: int) -> dict:
    source = open_source(drive, crop=config["crop"])
    cascade = build(config, source.image_size)
    out: dict = {"crop": config["crop"], "scale": config["scale"], "width": config["width"],
                 "network_input_hw": list(cascade.experts[0].input_size), "batches": {}}
    for batch in config["batches"]:
        frames = [source[i % len(source)] for i in range(batch)]
        out["points_per_frame"] = int(np.mean([len(f.points) for f in frames]))
        r = out["batches"][str(batch)] = bench_batch(cascade, frames, repeats, warmup)
        print(f"{name} batch {batch}: cascade {r['cascade_ms_per_frame']:.2f} ms/frame, 5 forwards "
              f"{5 * r['forward_ms_per_frame_per_expert']:.2f} ms/frame -> re-projection overhead "
              f"{100 * r['reprojection_overhead']:.1f} % (prepare, once per frame: "
              f"{r['prepare_ms_per_frame']:.2f} ms)")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", help="KITTI raw sample root (default: ../shared/data/kitti_raw_sample)")
    parser.add_argument("--quick", action="store_true", help="few repeats (smoke run)")
    args = parser.parse_args(argv)
    drive = kitti_sample_drive(args.root)
    if drive is None:
        sys.exit("bench_cascade: no KITTI raw sample (--root, $REGNET_KITTI_SAMPLE or ../shared/data); pass --root")
    repeats, warmup = (3, 1) if args.quick else (25, 3)
    torch.manual_seed(0)
    result = {"benchmark": "cascade", "quick": args.quick, "drive": str(drive), "machine": machine_info(),
              "experts": [{"max_rotation_deg": r, "max_translation_m": t} for r, t in RANGES], "configs": {}}
    for name, config in CONFIGS.items():
        result["configs"][name] = bench_config(name, config, drive, repeats, warmup)
    result["machine_end"] = {"load_average": os.getloadavg() if hasattr(os, "getloadavg") else None}
    path = write_result("cascade", result, quick=args.quick)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
