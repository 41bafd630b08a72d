"""GPU benchmark (``bench/gpu.sh``): one expert and the five-expert cascade on one CUDA device.

    bench/gpu.sh                                    # writes bench/results/gpu.json, prints a table last
    .venv/bin/python bench/bench_gpu.py --device cpu --size cpu_small --quick   # smoke run without a GPU

The paper's network (width 1, dual quaternion head, untrained: weights do not change the time) at the full
1242×375, batch 1, in inference mode:

* ``fp32``: TF32 off; ``tf32``: TF32 matmuls and convolutions;
* ``bf16``: TF32 + bf16 autocast; ``channels_last``: bf16 with channels-last model and inputs;
* ``compile``: ``channels_last`` through ``torch.compile`` (default mode);
* ``cuda_graphs``: ``channels_last`` captured once in a CUDA graph and replayed (static inputs).

Then batch-32 throughput (``channels_last``), training steps/s (batch 8; Adam, Euclidean loss; TF32 and
bf16 autocast) and the offline cascade per frame (:meth:`regnet_pl.cascade.Cascade.run_prepared`: five
experts with re-projection, TF32, on a real KITTI sample frame, or one synthetic frame when the sample
is missing, as on a machine that got the repository without ../shared). Latency: the median of 200
synchronised calls after 20 warm-up calls.
The paper's anchor: 7.3 ms per network on a TITAN X; goals: < 1 ms per network, cascade < 5 ms per frame.
Modes a device cannot run (TF32 and CUDA graphs need CUDA) are recorded as skipped with the reason; a mode
that raises (a ``torch.compile`` toolchain missing, a capture error) as failed with the error, and the others
still run: the exit status is then 1.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_cascade import CONFIGS, build  # noqa: E402
from common import kitti_sample_drive, machine_info, write_result  # noqa: E402

from regnet_pl.cascade import Preprocessing  # noqa: E402
from regnet_pl.models.regnet import RegNet, euclidean_loss  # noqa: E402

MODES = ("fp32", "tf32", "bf16", "channels_last", "compile", "cuda_graphs")
KITTI_IMAGE_HW = (375, 1242)


def _with_input_size(config: dict) -> dict:
    """A bench_cascade configuration (crop, scale, densify kernel, width) plus the network input it gives."""
    prep = Preprocessing(config["crop"], config["scale"], config["densify_kernel"], min_depth=1.0)
    return {**config, "input_size": prep.network_size(config["crop"] or KITTI_IMAGE_HW)}


SIZES = {"paper": _with_input_size(CONFIGS["paper_1242x375"]),
         "cpu_small": _with_input_size(CONFIGS["cpu_small_306x92"])}
PAPER_MS_PER_NETWORK = 7.3


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], device: torch.device, warmup: int, runs: int) -> dict:
    """Median / p10 / p90 milliseconds of ``fn`` over ``runs`` synchronised calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    q = statistics.quantiles(times, n=10) if len(times) >= 2 else [times[0]] * 9
    return {"median_ms": statistics.median(times), "p10_ms": q[0], "p90_ms": q[-1], "runs": runs}


def set_tf32(on: bool) -> None:
    torch.backends.cuda.matmul.allow_tf32 = on
    torch.backends.cudnn.allow_tf32 = on


def _autocast(device: torch.device, bf16: bool) -> contextlib.AbstractContextManager:
    # cache_enabled=False: autocast's weight-cast cache must not outlive a CUDA graph capture
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16, cache_enabled=False)


def forward_callable(mode: str, model: RegNet, image: torch.Tensor, depth: torch.Tensor,
                     device: torch.device) -> Callable[[], object]:
    """A no-argument forward of ``model`` on (image, depth) set up as ``mode`` (module docstring)."""
    set_tf32(mode != "fp32")
    bf16 = mode not in ("fp32", "tf32")
    if mode in ("channels_last", "compile", "cuda_graphs"):
        model = model.to(memory_format=torch.channels_last)
        image = image.contiguous(memory_format=torch.channels_last)
        depth = depth.contiguous(memory_format=torch.channels_last)
    net: Callable = torch.compile(model) if mode == "compile" else model

    def run() -> torch.Tensor:
        with torch.inference_mode(), _autocast(device, bf16):
            return net(image, depth)

    if mode != "cuda_graphs":
        return run
    stream = torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):  # warm-up on a side stream before capture, as the CUDA graph docs ask
        for _ in range(3):
            run()
    torch.cuda.current_stream(device).wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        run()
    return graph.replay


def skip_reason(mode: str, device: torch.device) -> str | None:
    if mode in ("tf32", "cuda_graphs") and device.type != "cuda":
        return f"{mode} needs a CUDA device"
    if mode == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        return "the device has no bf16"
    return None


def _model(size: dict, device: torch.device) -> RegNet:
    return RegNet(input_size=size["input_size"], width=size["width"]).to(device).eval()


def bench_forward(size: dict, device: torch.device, modes: list[str], warmup: int, runs: int) -> dict:
    h, w = size["input_size"]
    out = {}
    for mode in modes:
        reason = skip_reason(mode, device)
        if reason:
            out[mode] = {"skipped": reason}
            continue
        torch.manual_seed(0)
        model = _model(size, device)
        image, depth = torch.rand(1, 3, h, w, device=device), torch.rand(1, 1, h, w, device=device)
        try:
            out[mode] = timed(forward_callable(mode, model, image, depth, device), device, warmup, runs)
        except Exception as err:  # noqa: BLE001
            # one device session may be all a user gets: a compiler or graph-capture failure in one mode
            # must not cost the other modes' numbers; main() exits non-zero and the table says "failed"
            out[mode] = {"failed": f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"[:300]}
            print(f"forward {mode}: FAILED, {out[mode]['failed']}", file=sys.stderr, flush=True)
            continue
        finally:
            set_tf32(False)
        print(f"forward {mode}: {out[mode]['median_ms']:.3f} ms", flush=True)
    return out


def bench_throughput(size: dict, device: torch.device, batch: int, warmup: int, runs: int) -> dict:
    h, w = size["input_size"]
    model = _model(size, device)
    image, depth = torch.rand(batch, 3, h, w, device=device), torch.rand(batch, 1, h, w, device=device)
    t = timed(forward_callable("channels_last", model, image, depth, device), device, warmup, runs)
    set_tf32(False)
    return {**t, "batch": batch, "mode": "channels_last", "frames_per_s": batch * 1e3 / t["median_ms"]}


def _training_step_ms(size: dict, device: torch.device, bf16: bool, batch: int, warmup: int, runs: int) -> dict:
    h, w = size["input_size"]
    set_tf32(True)
    model = _model(size, device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    image, depth = torch.rand(batch, 3, h, w, device=device), torch.rand(batch, 1, h, w, device=device)
    target = torch.randn(batch, 8, device=device)

    def step() -> None:
        with _autocast(device, bf16):
            loss = euclidean_loss(model(image, depth).float(), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t = timed(step, device, warmup, runs)
    set_tf32(False)
    return {**t, "batch": batch, "steps_per_s": 1e3 / t["median_ms"], "samples_per_s": batch * 1e3 / t["median_ms"]}


def _matmul_mode(device: torch.device) -> str:
    """What the TF32 switch gives on ``device``: TF32 on CUDA, plain fp32 anywhere else."""
    return "tf32" if device.type == "cuda" else "fp32"


def bench_training(size: dict, device: torch.device, batch: int, warmup: int, runs: int) -> dict:
    out: dict = {_matmul_mode(device): _training_step_ms(size, device, False, batch, warmup, runs)}
    reason = skip_reason("bf16", device)
    out["bf16"] = {"skipped": reason} if reason else _training_step_ms(size, device, True, batch, warmup, runs)
    if device.type == "cuda":
        out["peak_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


def _frame(size: dict, scratch: Path, synthetic: bool):
    """The KITTI sample's first frame, or (``synthetic``, or the sample is missing) one synthetic frame
    written to ``scratch``."""
    from regnet_pl.data.rig import open_source
    from regnet_pl.data.synthetic import generate

    drive = None if synthetic else kitti_sample_drive()
    if drive is None:
        drive = generate(scratch, drives=1, frames=1, seed=0, progress=False)[0]
    return open_source(drive, crop=size["crop"])[0], str(drive)


def bench_cascade(size: dict, device: torch.device, warmup: int, runs: int, synthetic: bool) -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        frame, source = _frame(size, Path(scratch), synthetic)
    # sized from the frame's own image, which need not be KITTI_IMAGE_HW
    cascade = build(size, frame.image_size).to(device)
    set_tf32(True)
    prepared = cascade.prepare_frames([frame])
    T_init = torch.from_numpy(frame.T_cam_velo[None])
    h, w = cascade.experts[0].input_size
    image, depth = torch.rand(1, 3, h, w, device=device), torch.rand(1, 1, h, w, device=device)

    @torch.inference_mode()
    def forwards() -> None:
        for e in cascade.experts:
            e.model(image, depth)

    t = timed(lambda: cascade.run_prepared(prepared, T_init), device, warmup, runs)
    f = timed(forwards, device, warmup, runs)
    set_tf32(False)
    return {"frame": source, "mode": _matmul_mode(device), "cascade": t, "five_forwards": f,
            "reprojection_overhead": t["median_ms"] / f["median_ms"] - 1.0}


def table(result: dict) -> str:
    rows = [("what", "ms", "note")]
    for mode, r in result["forward_batch1"].items():
        if "skipped" in r or "failed" in r:
            rows.append((f"forward {mode}", "—", r.get("skipped") or f"FAILED: {r['failed']}"))
        else:
            rows.append((f"forward {mode}", f"{r['median_ms']:.3f}", f"p10 {r['p10_ms']:.3f} / p90 {r['p90_ms']:.3f}"))
    tp = result["throughput"]
    rows.append((f"forward batch {tp['batch']} ({tp['mode']})", f"{tp['median_ms']:.2f}",
                 f"{tp['frames_per_s']:.0f} frames/s"))
    for name, r in result["training"].items():
        if not isinstance(r, dict):
            continue
        if "skipped" in r:
            rows.append((f"training step {name}", "—", r["skipped"]))
        else:
            rows.append((f"training step {name} (batch {r['batch']})", f"{r['median_ms']:.2f}",
                         f"{r['steps_per_s']:.1f} steps/s, {r['samples_per_s']:.0f} samples/s"))
    if "peak_memory_mib" in result["training"]:
        rows.append(("training peak memory", "", f"{result['training']['peak_memory_mib']:.0f} MiB"))
    c = result["cascade"]
    rows.append(("cascade, 5 experts + re-projection", f"{c['cascade']['median_ms']:.2f}",
                 f"5 forwards {c['five_forwards']['median_ms']:.2f} ms, "
                 f"re-projection {100 * c['reprojection_overhead']:.0f} %"))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ["  ".join(v.ljust(widths[i]) for i, v in enumerate(r)) for r in rows]
    lines.insert(1, "  ".join("-" * x for x in widths))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", help="cuda, cuda:1, … (cpu: a smoke run of the script)")
    p.add_argument("--size", choices=sorted(SIZES), default="paper", help="network size (default paper)")
    p.add_argument("--modes", default=",".join(MODES), help=f"comma-separated forward modes ({', '.join(MODES)})")
    p.add_argument("--quick", action="store_true", help="few repeats: tests the script, not the numbers")
    p.add_argument("--synthetic-frame", action="store_true",
                   help="time the cascade on a synthetic frame even where the KITTI sample is present")
    p.add_argument("--out", type=Path, help="result file (default bench/results/gpu.json; gpu_quick.json with --quick)")
    args = p.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        p.error(f"--modes: unknown {', '.join(unknown)}; choose from {', '.join(MODES)}")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit(f"bench_gpu: --device {args.device} but torch {torch.__version__} sees no CUDA device "
                 f"(this build: CUDA {torch.version.cuda}); run it with a CUDA build of torch "
                 f"(bench/gpu.sh takes PYTHON=...), or with --device cpu")
    warmup, runs = (2, 5) if args.quick else (20, 200)
    size = SIZES[args.size]
    t0 = time.perf_counter()
    result = {"benchmark": "gpu", "quick": args.quick, "device": str(device), "size": args.size,
              "input_size_hw": list(size["input_size"]), "width": size["width"], "machine": machine_info(),
              "paper_ms_per_network": PAPER_MS_PER_NETWORK}
    result["forward_batch1"] = bench_forward(size, device, modes, warmup, runs)
    result["throughput"] = bench_throughput(size, device, 4 if args.quick else 32, warmup, max(3, runs // 10))
    result["training"] = bench_training(size, device, 2 if args.quick else 8, warmup, max(3, runs // 4))
    result["cascade"] = bench_cascade(size, device, warmup, max(3, runs // 4), args.synthetic_frame)
    timed_modes = {m: r["median_ms"] for m, r in result["forward_batch1"].items() if "median_ms" in r}
    best = min(timed_modes, key=timed_modes.get) if timed_modes else None
    result["goals"] = {
        "best_forward_mode": best,
        "forward_under_1ms": bool(best) and timed_modes[best] < 1.0,
        "cascade_under_5ms": result["cascade"]["cascade"]["median_ms"] < 5.0,
    }
    result["wall_s"] = time.perf_counter() - t0
    out = write_result("gpu", result, args.out, quick=args.quick)
    print(f"\nwrote {out} ({result['wall_s']:.0f} s)\n")
    print(table(result))
    failed = [m for m, r in result["forward_batch1"].items() if "failed" in r]
    if failed:
        print(f"\nbench_gpu: forward mode(s) failed: {', '.join(failed)} (errors in the table and the JSON)",
              file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
