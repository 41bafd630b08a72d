"""Synthetic data benchmark: full-size frames (image + LiDAR scan, written to disk) per second, one core.

    .venv/bin/python bench/bench_synthetic.py            # writes bench/results/synthetic.json
    .venv/bin/python bench/bench_synthetic.py --quick    # fewer frames (a smoke run), writes synthetic_quick.json

What is measured, pinned to one CPU core with single-threaded BLAS / OpenCV:

* per frame, over several drives (KITTI rig: 1242×375 camera 2, 64 × 2240 LiDAR rays): the camera
  image (:func:`camera.render`; its ray casting, :func:`camera._cast`, is timed again on its own right
  after), the scan (:func:`lidar.scan`), and writing (PNG encoding + the .bin/.txt files, temp file +
  rename); a frame is the sum of the three;
* end to end: :func:`regnet_pl.data.synthetic.generate` into a temporary folder (scene building,
  calibration, OXTS, timestamps, everything), frames per second of wall time;
* points per scan, rays per frame, and where the time goes (median ms per stage).

The issue's target is >= 2 frames/s per core. On a shared machine the load of other processes shows in
the spread (p10..p90); the minimum is the least disturbed run.
"""

from __future__ import annotations

import os

# BLAS threads must be fixed before NumPy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, summary, use_one_core, write_result  # noqa: E402

from regnet_pl.data.synthetic import Drive, DriveSpec, camera, generate, lidar, oxts  # noqa: E402  # noqa: E402
from regnet_pl.data.synthetic.writer import write_files  # noqa: E402

TARGET_FPS = 2.0


def stage_times(drives: int, frames: int) -> dict:
    per = {"frame": [], "camera": [], "camera_cast": [], "lidar": [], "write": []}
    points = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(drives):
            drive = Drive(DriveSpec(0, i, frames, "kitti"))
            folder = Path(tmp) / f"d{i}"
            for sub in ("image_02/data", "velodyne_points/data", "oxts/data"):
                (folder / sub).mkdir(parents=True)
            drive.frame(0)  # warm-up: scene, rig, cached rays
            for k in range(frames):
                prims = drive.primitives(k)
                T_velo, T_cam = drive.poses(k)
                rng = np.random.default_rng(k)
                t0 = time.perf_counter()
                image = camera.render(
                    prims,
                    drive.scene.street,
                    drive.scene.lighting,
                    drive.rig.K,
                    drive.rig.image_size,
                    T_cam,
                    rng,
                )
                t1 = time.perf_counter()
                scan = lidar.scan(prims, drive.scene.street, T_velo, rng)
                t2 = time.perf_counter()
                write_files(folder, k, image, scan, oxts.format_packet(oxts.packet(drive.scene, k / 10)))
                t3 = time.perf_counter()
                camera._cast(prims, drive.rig.K, drive.rig.image_size, T_cam)
                t4 = time.perf_counter()
                per["camera"].append(t1 - t0)
                per["lidar"].append(t2 - t1)
                per["write"].append(t3 - t2)
                per["frame"].append(t3 - t0)
                per["camera_cast"].append(t4 - t3)
                points.append(len(scan))
    return {"stages": {k: summary(v) for k, v in per.items()}, "points": points}


def end_to_end(drives: int, frames: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate(tmp, drives=drives, frames=frames, seed=0, progress=False)
        wall = time.perf_counter() - t0
    return {
        "drives": drives,
        "frames_per_drive": frames,
        "seconds": wall,
        "frames_per_s": drives * frames / wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few frames: a smoke run of the script")
    args = parser.parse_args()
    cpu = use_one_core()
    drives, frames = (1, 2) if args.quick else (3, 6)
    stages = stage_times(drives, frames)
    e2e = end_to_end(1, 3) if args.quick else end_to_end(2, 10)
    med = {k: v["median_ms"] for k, v in stages["stages"].items()}
    frame_ms = med["frame"]
    result = {
        "what": "synthetic KITTI-raw frames (1242x375 image + HDL-64E-like scan, written) per s, one core",
        "machine": machine_info(),
        "pinned_cpu": cpu,
        "quick": args.quick,
        "frames_timed": len(stages["points"]),
        "frames_per_s": {
            "median": 1000.0 / frame_ms,
            "best": 1000.0 / stages["stages"]["frame"]["min_ms"],
            "end_to_end_generate": e2e["frames_per_s"],
        },
        "target_frames_per_s": TARGET_FPS,
        "meets_target": 1000.0 / frame_ms >= TARGET_FPS,
        "stages_ms": stages["stages"],
        "share_of_frame": {
            "camera_ray_casting": med["camera_cast"] / frame_ms,
            "camera_shading_and_noise": (med["camera"] - med["camera_cast"]) / frame_ms,
            "lidar": med["lidar"] / frame_ms,
            "png_and_files": med["write"] / frame_ms,
        },
        "points_per_scan": {
            "median": statistics.median(stages["points"]),
            "min": min(stages["points"]),
            "max": max(stages["points"]),
        },
        "rays_per_frame": {"camera": 375 * 1242, "lidar": 64 * lidar.N_AZIMUTH},
        "end_to_end": e2e,
    }
    path = write_result("synthetic", result, quick=args.quick)
    print(
        f"{result['frames_per_s']['median']:.2f} frames/s median ({frame_ms:.0f} ms/frame; best "
        f"{result['frames_per_s']['best']:.2f}), generate(): {e2e['frames_per_s']:.2f} frames/s; "
        f"points/scan median {result['points_per_scan']['median']:.0f} -> {path}"
    )
    for k, v in result["share_of_frame"].items():
        print(f"  {k:<26} {100 * v:5.1f} %")


if __name__ == "__main__":
    main()
