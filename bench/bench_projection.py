"""Projection benchmark: z-buffered inverse depth + densify vs a naive NumPy projection, on one CPU core.

    .venv/bin/python bench/bench_projection.py            # writes bench/results/projection.json
    .venv/bin/python bench/bench_projection.py --quick    # few repeats, writes projection_quick.json

What is compared, on a real KITTI raw frame (../shared/data/kitti_raw_sample, or --root / the
REGNET_KITTI_SAMPLE variable):

* ``regnet_pl``: :func:`regnet_pl.projection.project_inverse_depth` (true z-buffer) followed by
  :func:`regnet_pl.projection.densify` (5×5 max-pool), float32 points;
* ``naive_numpy``: the projection of the public RegNet reimplementations — homogeneous float64
  coordinates via ``np.hstack``, ``K @ (T @ X)``, division, a mask, truncation to int and
  ``depth[v, u] = 1 / z`` (the last write wins, no z-buffer, no densify).

Both run in turn on the same pinned core (interleaved: a, b, a, b, …), so their ratio is robust to the
load of a shared machine; absolute times are reported with the machine they came from. Then: scaling
with the number of points (30k → 480k: random subsets and jittered copies of the real scan) and with the
image size (K scaled with the image), and a per-stage profile of regnet_pl's projection, timed stage by
stage on the same private functions the public one calls.
"""

from __future__ import annotations

import os

# BLAS threads must be fixed before NumPy is imported: the naive baseline's matmuls would go parallel.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import kitti_sample_root, machine_info, summary, time_interleaved, use_one_core, write_result  # noqa: E402, E501

from regnet_pl import projection as proj  # noqa: E402
from regnet_pl.data.kitti import KittiRawDrive  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TARGET_MS = 1.5
TARGET_SPEEDUP = 2.0
POINT_COUNTS = (30_000, 60_000, 120_000, 240_000, 480_000)
IMAGE_SCALES = (0.5, 1.0, 2.0)
KERNEL = 5


def naive_numpy_projection(points: np.ndarray, K: np.ndarray, T: np.ndarray,
                           image_size: tuple[int, int]) -> np.ndarray:
    """Inverse-depth image the way the public reimplementations build it (last write wins)."""
    h, w = image_size
    xyz1 = np.hstack((points[:, :3], np.ones((points.shape[0], 1)))).T
    cam = K @ (T[:3] @ xyz1)
    z = cam[2]
    uv = (cam[:2] / z).T
    mask = (uv[:, 0] > 0) & (uv[:, 0] < w) & (uv[:, 1] > 0) & (uv[:, 1] < h) & (z > 0)
    uv = uv[mask].astype(np.uint32)
    depth = np.zeros((h, w), dtype=np.float32)
    depth[uv[:, 1], uv[:, 0]] = 1.0 / z[mask]
    return depth


def resample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points from a real scan: a random subset, or jittered copies (σ = 2 cm) when n > len(scan)."""
    if n <= len(points):
        return points[np.sort(rng.choice(len(points), n, replace=False))]
    jitter = np.array([1, 1, 1, 0], np.float32)  # positions only, not reflectance
    tiles = [points] + [points + rng.normal(0, 0.02, points.shape).astype(np.float32) * jitter
                        for _ in range(-(-n // len(points)) - 1)]
    return np.ascontiguousarray(np.concatenate(tiles)[:n])


def scaled_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """K for an image resized by ``scale`` (pixel centres at integer coordinates)."""
    Ks = K.copy()
    Ks[:2] *= scale
    Ks[:2, 2] += 0.5 * scale - 0.5
    return Ks


def _project_densify(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor, size: tuple[int, int],
                     in_place: bool) -> torch.Tensor:
    depth = proj.project_inverse_depth(points, K, T, size)
    return proj.densify(depth, KERNEL, out=depth if in_place else None)


def compare(points: np.ndarray, K: np.ndarray, T: np.ndarray, size: tuple[int, int], repeats: int,
            warmup: int) -> dict:
    pts_t, K_t, T_t = torch.from_numpy(points), torch.from_numpy(K), torch.from_numpy(T)
    fns = {
        "regnet_pl": lambda: _project_densify(pts_t, K_t, T_t, size, in_place=False),
        "regnet_pl_densify_in_place": lambda: _project_densify(pts_t, K_t, T_t, size, in_place=True),
        "naive_numpy": lambda: naive_numpy_projection(points, K, T, size),
    }
    times = time_interleaved(fns, repeats, warmup)
    out = {name: summary(t) for name, t in times.items()}
    out["speedup_median"] = out["naive_numpy"]["median_ms"] / out["regnet_pl"]["median_ms"]
    out["speedup_median_densify_in_place"] = (out["naive_numpy"]["median_ms"]
                                              / out["regnet_pl_densify_in_place"]["median_ms"])
    return out


STAGES = (
    "matrices (NumPy, host): K·T, 5 affine rows",
    "transform: NumPy matmul (one BLAS thread), 3 rows x N",
    "z + field-of-view test (fused, loose), N",
    "compaction: nonzero, N",
    "candidates: gather + u/v rows (matmul), k",
    "u/v rounding + exact bounds test, k",
    "z-buffer: zero image + scatter_reduce_ amax",
    f"dilation: densify {KERNEL}x{KERNEL} (cv2.dilate)",
)


def _staged_run(pts: torch.Tensor, K: torch.Tensor, T: torch.Tensor, size: tuple[int, int],
                md: float) -> list[float]:
    """project_inverse_depth + densify on the CPU path, stage by stage, with a clock between stages."""
    t = [time.perf_counter()]
    p = pts.numpy()
    A = proj._weights(K, T, size, p.shape[2]).astype(p.dtype)
    t.append(time.perf_counter())
    r = proj._transform_numpy(p, A[:, :3])
    t.append(time.perf_counter())
    keep = proj._loose_test_numpy(r, md, None)
    t.append(time.perf_counter())
    idx = np.flatnonzero(keep)
    t.append(time.perf_counter())
    bounds = proj._frame_bounds(idx, *p.shape[:2])
    Z = np.take(r[:, 2].reshape(-1), idx)
    xy = proj._candidate_xy_numpy(p, A, idx, bounds)
    t.append(time.perf_counter())
    flat, inv = proj._pixel_index_numpy(xy, Z, bounds, size)
    t.append(time.perf_counter())
    depth = proj._zbuffer(torch.from_numpy(flat), torch.from_numpy(inv), (p.shape[0], *size))
    t.append(time.perf_counter())
    proj.densify(depth[0], KERNEL)
    t.append(time.perf_counter())
    return [b - a for a, b in zip(t, t[1:], strict=False)]


def profile(points: np.ndarray, K: np.ndarray, T: np.ndarray, size: tuple[int, int], repeats: int,
            warmup: int) -> dict:
    """Where the time of project_inverse_depth + densify goes on the real frame (CPU path).

    Stages run back to back as in the real call (so each pays the cache misses the previous ones cause:
    they touch ~8 MB, an L2 holds 2 MB), with a clock between them; median per stage. Also: the whole
    transform → pixel indices part on the CPU fast path and on the device-generic torch path (what runs
    on a GPU), and the transform alone in NumPy and in torch, interleaved on this CPU.
    """
    md = 0.1
    pts, K_t, T_t = torch.from_numpy(points)[None], torch.from_numpy(K), torch.from_numpy(T)
    for _ in range(warmup):
        _staged_run(pts, K_t, T_t, size, md)
    runs = np.array([_staged_run(pts, K_t, T_t, size, md) for _ in range(repeats)]) * 1e3
    stages = dict(zip(STAGES, np.median(runs, axis=0).tolist(), strict=True))
    stages["sum of stage medians"] = float(np.median(runs, axis=0).sum())
    stages["median of totals"] = float(np.median(runs.sum(axis=1)))

    A = proj._weights(K, T, size, pts.shape[-1]).astype(np.float32)
    A_t = torch.from_numpy(A)
    p = pts.numpy()
    fns = {
        "cpu_fast_path_numpy": lambda: proj._indices_numpy(p, A, size, md, None),
        "generic_torch_path": lambda: proj._indices_torch(proj._transform(pts, A_t[:, :3]), pts, A_t, size, md, None),
        "numpy_matmul_one_blas_thread": lambda: proj._transform_numpy(p, A[:, :3]),
        "torch_bmm": lambda: proj._transform(pts, A_t[:, :3]),
    }
    ms = {name: statistics.median(t) * 1e3 for name, t in time_interleaved(fns, repeats, warmup).items()}
    paths = {k: ms[k] for k in ("cpu_fast_path_numpy", "generic_torch_path")}
    transform = {k: ms[k] for k in ("numpy_matmul_one_blas_thread", "torch_bmm")}
    keep = proj._loose_test_numpy(proj._transform_numpy(p, A[:, :3]), md, None)
    depth = proj.project_inverse_depth(pts[0], K_t, T_t, size, md)
    return {"stages_ms": stages, "points": len(points), "candidates": int(keep.sum()),
            "pixels_filled": int((depth > 0).sum()), "transform_to_indices_ms": paths,
            "transform_ms": transform}


def warm_allocator() -> str:
    """Allocate and free one 30 MiB block before timing, as any long-running process has done.

    glibc raises its mmap threshold to the size of the largest mmap'ed block freed so far (up to 32 MiB)
    and its trim threshold to twice that. Left cold, that happens at some point mid-run (here: after the
    480k-point case), and every image-sized buffer allocated before it costs fresh, page-faulting
    memory — which moved both implementations by 0.7-1.5 ms within one run.
    """
    block = np.ones(30 * 2**20 // 8)
    del block
    return "glibc, warmed by one 30 MiB allocation freed before timing"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", help="KITTI raw sample root (default: ../shared/data/kitti_raw_sample)")
    parser.add_argument("--repeats", type=int, default=400, help="timed calls per measurement")
    parser.add_argument("--quick", action="store_true",
                        help="20 repeats, a smoke run; writes bench/results/projection_quick.json")
    args = parser.parse_args(argv)
    repeats = 20 if args.quick else args.repeats
    warmup = max(5, repeats // 10)
    cpu = use_one_core()
    allocator = warm_allocator()

    root = kitti_sample_root(args.root)
    if root is None:
        sys.exit("bench_projection: no KITTI raw sample (--root, $REGNET_KITTI_SAMPLE or ../shared/data); pass --root")
    drive = KittiRawDrive(root, "2011_09_26", "unknown")
    frame = drive[0]
    points = np.ascontiguousarray(frame.points, dtype=np.float32)
    K, T, size = frame.K, frame.T_cam_velo, frame.image_size
    rng = np.random.default_rng(0)

    result: dict = {
        "benchmark": "projection",
        "machine": machine_info() | {"pinned_cpu": cpu, "allocator": allocator},
        "frame": {"id": frame.frame_id, "points": len(points), "image_size_hw": list(size)},
        "densify_kernel": KERNEL,
        "repeats": repeats,
        "targets": {"regnet_pl_median_ms_max": TARGET_MS, "speedup_min": TARGET_SPEEDUP},
    }
    single = compare(points, K, T, size, repeats, warmup)
    result["single_frame"] = single
    result["profile"] = profile(points, K, T, size, repeats, warmup)

    result["scaling_points"] = []
    for n in POINT_COUNTS:
        r = compare(resample(points, n, rng), K, T, size, max(repeats // 4, 10), warmup)
        result["scaling_points"].append({"points": n} | r)
    result["scaling_image"] = []
    for s in IMAGE_SCALES:
        hw = (round(size[0] * s), round(size[1] * s))
        r = compare(points, scaled_intrinsics(K, s), T, hw, max(repeats // 4, 10), warmup)
        result["scaling_image"].append({"image_size_hw": list(hw)} | r)
    result["meets_targets"] = {
        "time": single["regnet_pl"]["median_ms"] <= TARGET_MS,
        "speedup": single["speedup_median"] >= TARGET_SPEEDUP,
    }
    path = write_result("projection", result, quick=args.quick)

    m = result["machine"]
    print(f"{m['cpu_model']}, pinned to CPU {cpu}, torch {m['torch']} ({m['torch_threads']} thread), "
          f"load average {tuple(round(x, 2) for x in m['load_average'])}")
    print(f"frame {frame.frame_id}: {len(points)} points, {size[1]}x{size[0]}, densify {KERNEL}x{KERNEL}, "
          f"median of {repeats} interleaved calls (scaling: {max(repeats // 4, 10)})\n")
    print(f"{'case':<20}{'regnet_pl':>11}{'in place':>10}{'naive':>9}{'speedup':>9}{'in place':>10}")
    rows = [("real frame", single)]
    rows += [(f"{r['points'] // 1000}k points", r) for r in result["scaling_points"]]
    rows += [(f"image {r['image_size_hw'][1]}x{r['image_size_hw'][0]}", r) for r in result["scaling_image"]]
    for label, r in rows:
        ms = [r[k]["median_ms"] for k in ("regnet_pl", "regnet_pl_densify_in_place", "naive_numpy")]
        print(f"{label:<20}{ms[0]:>8.3f} ms{ms[1]:>7.3f} ms{ms[2]:>6.3f} ms"
              f"{r['speedup_median']:>8.2f}x{r['speedup_median_densify_in_place']:>9.2f}x")
    print("\nprofile of regnet_pl on the real frame (median ms per stage, CPU path):")
    for name, ms in result["profile"]["stages_ms"].items():
        print(f"  {name:<52}{ms:>8.3f}")
    paths, transform = result["profile"]["transform_to_indices_ms"], result["profile"]["transform_ms"]
    print(f"  transform -> pixel indices: CPU fast path {paths['cpu_fast_path_numpy']:.3f} ms, "
          f"generic torch path {paths['generic_torch_path']:.3f} ms")
    print(f"  transform alone: NumPy matmul {transform['numpy_matmul_one_blas_thread']:.3f} ms, "
          f"torch bmm {transform['torch_bmm']:.3f} ms")
    print(f"\ntargets (real frame, regnet_pl): <= {TARGET_MS} ms "
          f"{'met' if result['meets_targets']['time'] else 'MISSED'}, >= {TARGET_SPEEDUP}x naive "
          f"{'met' if result['meets_targets']['speedup'] else 'MISSED'}; wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
