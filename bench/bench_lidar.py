"""How much a cascade's estimate depends on what the LiDAR's scan holds besides the pose: the sensor's beam layout,
and tall objects close by. The same streets and images, scanned by other layouts.

    .venv/bin/python bench/bench_lidar.py                                  # the bench-accuracy cascade
    .venv/bin/python bench/bench_lidar.py --cascade plain=runs/bench_finetune/offline.yaml \\
        --cascade lidar=runs/bench_finetune_lidar/offline.yaml

A calibration network should read the LiDAR-to-camera pose from how the scan lines up with the image, not from
where one sensor's rings always meet the road. Held-out synthetic drives (seed 21, ``--drives`` × ``--frames``) are
written once per condition of :data:`CONDITIONS` into data/bench_lidar/<layout>_<traffic> (``--data-dir``; kept
for reruns). The layouts (``regnet synth --lidar``): ``hdl64e``, the data sheet's, which the bench's training
drives have; ``hdl64e-kitti``, the HDL-64E in KITTI's car, whose lower block is 1.2° shallower; ``random``, a
layout of its own per drive. The traffic (``--traffic``): light, as in the bench's training drives, or heavy, with
lorries and buses close by. Conditions of one traffic share the streets, rigs and camera images; only the scans
differ. Every cascade runs :func:`regnet_pl.calibrate.estimate` (median-filtered, what ``regnet calibrate``
reports) from each drive's own calibration and from ``--passes`` starts in ±10° / ±0.25 m per axis, the same
starts everywhere. Recorded per condition: the error (geodesic angle, translation norm), the signed error of the
camera's position in the LiDAR frame (x forward, y left, z up; a layout learnt by heart shows as a bias in x), and
the shift from the estimate of the same start and drive under the data sheet's layout. The KITTI raw sample
(--root / REGNET_KITTI_SAMPLE / ../shared/data), KITTI's own layout, gets the same record without a shift.
Writes ``bench/results/lidar.json``; about 2 min per cascade on one core, plus ~1 min to write the drives the
first time.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    add_cascades_argument,
    add_kitti_arguments,
    kitti_drive_or_exit,
    machine_info,
    mean_of,
    named_cascades,
    pose_error_of,
    uniform_starts,
    write_result,
)

from regnet_pl.calibrate import estimate, transform_from_params  # noqa: E402
from regnet_pl.cascade import Cascade  # noqa: E402
from regnet_pl.data.rig import open_source  # noqa: E402
from regnet_pl.data.synthetic import generate  # noqa: E402

RANGE = (10.0, 0.25)  # degrees, metres per axis
# name → (LiDAR layout, traffic, the condition of the same streets and images that its shift is measured from)
CONDITIONS: dict[str, tuple[str, str, str | None]] = {
    "hdl64e": ("hdl64e", "light", None),
    "hdl64e-kitti": ("hdl64e-kitti", "light", "hdl64e"),
    "random": ("random", "light", "hdl64e"),
    "hdl64e, heavy traffic": ("hdl64e", "heavy", None),
    "hdl64e-kitti, heavy traffic": ("hdl64e-kitti", "heavy", "hdl64e, heavy traffic"),
}
DATA = REPO / "data" / "bench_lidar"
SEED = 21  # not a seed of any training set


def camera_in_lidar(T_cam_velo: np.ndarray) -> np.ndarray:
    """The camera's centre in the LiDAR frame (metres) of a 4×4 LiDAR → camera transform."""
    return -T_cam_velo[:3, :3].T @ T_cam_velo[:3, 3]


def estimates(cascade: Cascade, drive: Path, starts: list[np.ndarray], frames: int) -> tuple[np.ndarray, list]:
    """(the drive's own T_cam_velo, the filtered estimate from each start H_gt · φ)."""
    source = open_source(drive, crop=cascade.crop)
    n = min(frames, len(source))
    indices = np.linspace(0, len(source) - 1, n).round().astype(int).tolist()
    T_gt = np.asarray(source.T_cam_velo, np.float64)
    return T_gt, [estimate(cascade, source, T_gt @ transform_from_params(p), indices, overlays=0,
                           progress=False).T_final for p in starts]


def record(T_gt: list[np.ndarray], Ts: list[list[np.ndarray]], reference: list[list[np.ndarray]] | None = None,
           reference_name: str | None = None) -> dict:
    """Means over drives and starts: error, signed camera-position error in the LiDAR frame, shift from
    ``reference`` (the estimates of the same drives and starts under another condition)."""
    pairs = [(T, g) for g, row in zip(T_gt, Ts, strict=True) for T in row]
    bias = np.mean([camera_in_lidar(T) - camera_in_lidar(g) for T, g in pairs], axis=0)
    out = {"error": mean_of([pose_error_of(T, g) for T, g in pairs]),
           "camera_position_error_m": dict(zip("xyz", map(float, bias), strict=True))}
    if reference is not None:
        out["shift_from"] = reference_name
        out["shift"] = mean_of([pose_error_of(T, R) for row, ref in zip(Ts, reference, strict=True)
                              for T, R in zip(row, ref, strict=True)])
    return out


def _line(label: str, row: dict) -> str:
    e, b = row["error"], row["camera_position_error_m"]
    text = (f"{label}: error {e['angle_deg']:5.2f}° / {100 * e['translation_m']:5.1f} cm, camera position "
            f"x {100 * b['x']:+6.1f} y {100 * b['y']:+6.1f} z {100 * b['z']:+6.1f} cm")
    shift = row.get("shift")
    return text + (f", shift {shift['angle_deg']:4.2f}° / {100 * shift['translation_m']:4.1f} cm" if shift else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_cascades_argument(parser)
    parser.add_argument("--drives", type=int, default=2, help="held-out drives per condition (default 2)")
    parser.add_argument("--frames", type=int, default=10, help="frames per drive (default 10)")
    parser.add_argument("--no-kitti", action="store_true", help="leave out the KITTI raw sample")
    parser.add_argument("--data-dir", type=Path, default=DATA,
                        help="where the held-out drives are written, one folder per condition (default "
                        "data/bench_lidar)")
    add_kitti_arguments(parser, "lidar", 8, "random starts in ±10° / ±0.25 m", min_passes=0)
    args = parser.parse_args(argv)
    for key in ("drives", "frames"):
        if getattr(args, key) < 1:
            parser.error(f"--{key} must be >= 1, got {getattr(args, key)}")
    cascades = named_cascades("bench_lidar", args.cascade)
    kitti = None if args.no_kitti else kitti_drive_or_exit("bench_lidar", args.root)
    torch.set_num_threads(1)
    drives = {name: generate(args.data_dir / f"{layout}_{traffic}", drives=args.drives, frames=args.frames, seed=SEED,
                             lidar=layout, traffic=traffic, progress=False)
              for name, (layout, traffic, _) in CONDITIONS.items()}
    starts = uniform_starts(args.seed, args.passes, *RANGE)

    results: dict[str, dict] = {}
    for name, path in cascades:
        cascade = Cascade.from_yaml(path)
        rows: dict[str, dict] = {}
        estimated: dict[str, list] = {}
        for condition, (_, _, ref) in CONDITIONS.items():  # a reference comes before the conditions measured from it
            T_gt, Ts = zip(*(estimates(cascade, d, starts, args.frames) for d in drives[condition]), strict=True)
            estimated[condition] = list(Ts)
            rows[condition] = record(list(T_gt), list(Ts), estimated.get(ref), ref)
            print(_line(f"{name:>12} {condition:>27}", rows[condition]), flush=True)
        if kitti is not None:
            T_gt, Ts = estimates(cascade, kitti, starts, args.frames)
            rows["kitti_sample"] = record([T_gt], [Ts], None)
            print(_line(f"{name:>12} {'KITTI sample':>27}", rows["kitti_sample"]), flush=True)
        results[name] = {"cascade": path, "conditions": rows}

    result = {
        "benchmark": "lidar",
        "machine": machine_info(),
        "range": {"rotation_deg": RANGE[0], "translation_m": RANGE[1]},
        "passes": args.passes,
        "seed": args.seed,
        "drives": {"seed": SEED, "count": args.drives, "frames": args.frames,
                   "conditions": {k: {"lidar": v[0], "traffic": v[1]} for k, v in CONDITIONS.items()}},
        "kitti_sample": str(kitti) if kitti else None,
        "cascades": results,
    }
    path = write_result("lidar", result, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
