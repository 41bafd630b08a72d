"""Model benchmark: FLOPs, forward latency vs a measured matmul rate, training throughput, peak memory.

    .venv/bin/python bench/bench_model.py            # writes bench/results/model.json
    .venv/bin/python bench/bench_model.py --quick    # fewer repeats (a smoke run), writes model_quick.json

Configurations (dual quaternion head, depth_width 0.5):

* ``paper_1242x375``: the paper's network (width 1) at KITTI raw resolution, batch 1;
* ``paper_crop_1224x370``: the same at ``conf/kitti_paper.yaml``'s common crop, batch 1;
* ``cpu_small_306x92``: ``conf/cpu_small.yaml`` (width 0.25, data scale 0.25 of the 370×1224 crop,
  batch 8).

Each configuration runs in its own subprocess so its peak RSS is its own: inference (batch 1 and the
config's batch) runs first and its peak is read before training starts. In that process, between timing
the forward pass and the training step, a large fp32 ``torch.mm`` measures the matrix-multiply rate the
same threads reach, and the model's achieved FLOP/s is reported as a fraction of it (side by side, same
load on the machine).
FLOPs come from ``torch.utils.flop_counter.FlopCounterMode`` (2 per multiply-add; convolutions and
linear layers only, pooling/ReLU not counted). Training samples/s: forward + Euclidean loss + backward
+ Adam step on in-memory tensors (no data loading), median step time after warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, summary, write_result  # noqa: E402

CONFIGS: dict[str, dict] = {
    "paper_1242x375": {"input_size": (375, 1242), "width": 1.0, "batch": 1},
    "paper_crop_1224x370": {"input_size": (370, 1224), "width": 1.0, "batch": 1},
    "cpu_small_306x92": {"input_size": (92, 306), "width": 0.25, "batch": 8},
}


def _timed(fn, min_runs: int, min_seconds: float, warmup: int) -> list[float]:
    """Seconds per call of ``fn`` after ``warmup`` calls: at least ``min_runs`` and ``min_seconds``."""
    for _ in range(warmup):
        fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < min_runs or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def _matmul(n: int, quick: bool) -> dict:
    """fp32 n×n·n×n matmul rate in FLOP/s: median and best (least disturbed by other processes)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    runs, seconds = (3, 0.5) if quick else (8, 2.0)
    times = _timed(lambda: torch.mm(a, b), min_runs=runs, min_seconds=seconds, warmup=2)
    return {"median": 2.0 * n**3 / statistics.median(times), "best": 2.0 * n**3 / min(times)}


def _worker(name: str, quick: bool) -> dict:
    from regnet_pl.models import RegNet, euclidean_loss

    cfg = CONFIGS[name]
    torch.manual_seed(0)
    model = RegNet(input_size=cfg["input_size"], width=cfg["width"], lr=1e-5)
    h, w = cfg["input_size"]
    batch = cfg["batch"]
    params = sum(p.numel() for p in model.parameters())
    fc_params = sum(p.numel() for p in model.network.fc1.parameters())
    one = (torch.rand(1, 3, h, w), torch.rand(1, 1, h, w))
    full = (torch.rand(batch, 3, h, w), torch.rand(batch, 1, h, w))
    target = torch.randn(batch, 8)

    def rss_mib() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    rss_built = rss_mib()
    # inference first, so the process's peak RSS at its end is the inference peak (ru_maxrss only grows);
    # the matmul's 48 MiB of operands come after it
    model.eval()
    with torch.inference_mode():
        with FlopCounterMode(display=False) as counter:
            model(*one)
    forward_flops = counter.get_total_flops()
    runs, secs = (3, 0.5) if quick else (20, 5.0)
    with torch.inference_mode():
        fwd1 = summary(_timed(lambda: model(*one), runs, secs, warmup=3))
        fwdb = summary(_timed(lambda: model(*full), runs, secs, warmup=2)) if batch > 1 else fwd1
    rss_inference = rss_mib()
    mm = _matmul(2048, quick)

    model.train()
    optimizer = model.configure_optimizers()

    def train_step() -> None:
        optimizer.zero_grad(set_to_none=True)
        euclidean_loss(model(*full), target).backward()
        optimizer.step()

    with FlopCounterMode(display=False) as counter:
        optimizer.zero_grad(set_to_none=True)
        euclidean_loss(model(*full), target).backward()
    train_flops = counter.get_total_flops()
    train = summary(_timed(train_step, 3 if quick else 10, 1.0 if quick else 8.0, warmup=2))

    def rate(flops: float, ms: float) -> float:
        return flops / (ms / 1e3)

    return {
        "input_size_hw": [h, w],
        "width": cfg["width"],
        "batch": batch,
        "params": params,
        "fc1_params": fc_params,
        "forward_flops_batch1": forward_flops,
        "train_step_flops": train_flops,
        "matmul_2048_fp32_gflops": mm["median"] / 1e9,
        "matmul_2048_fp32_best_gflops": mm["best"] / 1e9,
        "forward_batch1": fwd1,
        "forward_batch1_gflops": rate(forward_flops, fwd1["median_ms"]) / 1e9,
        # median over median, and best over best (both least disturbed by the other processes)
        "forward_batch1_fraction_of_matmul": rate(forward_flops, fwd1["median_ms"]) / mm["median"],
        "forward_batch1_best_fraction_of_matmul": rate(forward_flops, fwd1["min_ms"]) / mm["best"],
        "forward_batch": fwdb,
        "inference_samples_per_s": batch / (fwdb["median_ms"] / 1e3),
        "forward_batch_best_fraction_of_matmul": rate(batch * forward_flops, fwdb["min_ms"]) / mm["best"],
        "train_step": train,
        "train_samples_per_s": batch / (train["median_ms"] / 1e3),
        "train_fraction_of_matmul": rate(train_flops, train["median_ms"]) / mm["median"],
        "train_best_fraction_of_matmul": rate(train_flops, train["min_ms"]) / mm["best"],
        # peak resident set of the process: model built; after inference at batch 1 and `batch`; after
        # training steps at `batch` (forward, backward, Adam state)
        "rss_after_build_mib": rss_built,
        "peak_rss_inference_mib": rss_inference,
        "peak_rss_training_mib": rss_mib(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats: tests the script, not the numbers")
    parser.add_argument("--out", type=Path, help="result file (default bench/results/model.json; model_quick.json "
                        "with --quick)")
    parser.add_argument("--only", choices=sorted(CONFIGS), action="append", help="run only these configs")
    parser.add_argument("--worker", choices=sorted(CONFIGS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(args.worker, args.quick)))
        return 0

    load_start = os.getloadavg()[0]
    results = {}
    for name in args.only or CONFIGS:
        cmd = [sys.executable, __file__, "--worker", name] + (["--quick"] if args.quick else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            raise SystemExit(f"bench_model: config {name} failed (exit {proc.returncode})")
        results[name] = json.loads(proc.stdout.strip().splitlines()[-1])
        r = results[name]
        fwd = r["forward_batch1"]
        print(
            f"{name:22s} {r['forward_flops_batch1'] / 1e9:7.2f} GFLOP/fwd  "
            f"fwd {fwd['median_ms']:7.1f} ms (best {fwd['min_ms']:.1f})  "
            f"{r['forward_batch1_best_fraction_of_matmul']:.2f} of mm "
            f"({r['matmul_2048_fp32_best_gflops']:.0f} GFLOP/s best)  "
            f"train {r['train_samples_per_s']:6.1f} samples/s  peak inference {r['peak_rss_inference_mib']:.0f} / "
            f"training {r['peak_rss_training_mib']:.0f} MiB"
        )
    payload = {
        "benchmark": "model",
        "load_average_1min_start": load_start,
        "quick": args.quick,
        "created_unix": time.time(),
        "machine": machine_info(),
        "configs": results,
    }
    print(f"wrote {write_result('model', payload, args.out, quick=args.quick)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
