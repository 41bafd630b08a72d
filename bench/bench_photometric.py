"""How much a cascade's estimate depends on the camera's look: real and synthetic frames under fixed
photometric changes.

    .venv/bin/python bench/bench_photometric.py                                       # the bench-accuracy cascade
    .venv/bin/python bench/bench_photometric.py --cascade plain=runs/bench_finetune/offline.yaml \\
        --cascade jitter=runs/bench_finetune_photometric/offline.yaml

The geometry of a frame does not change when its exposure, contrast, colour or focus does, so neither should
a calibration. On each drive (``--data``; default: the KITTI raw sample, ../shared/data/kitti_raw_sample or
--root / REGNET_KITTI_SAMPLE, and the accuracy bench's held-out synthetic drive when it is there), whose own
calibration is the truth, ``--frames`` frames spread over the drive, every cascade runs
:func:`regnet_pl.calibrate.estimate` (median-filtered, what ``regnet calibrate`` reports) from the folder's own
calibration and from ``--passes`` starts H_init = H_gt · φ drawn in ±10° / ±0.25 m per axis (the same starts
for every drive, cascade and image variant), once on the images as recorded and once under each change of
:data:`VARIANTS`. Recorded per variant: the estimate's error (geodesic angle, translation norm) and its shift
from the estimate of the same start on the recorded images. The first variant, a brightness change of 2 of
255 levels that no one can see, is the floor: how far the estimate moves for nothing. The second, a flat grey
image, is the other end: how far it moves without any image. A cascade that calibrates from the geometry
stays near the floor under every photometric change (the rest; their mean is ``mean_shift``). Writes
``bench/results/photometric.json``; about a minute per cascade and drive on one core.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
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
from regnet_pl.data.frame import Frame  # noqa: E402
from regnet_pl.data.rig import open_source  # noqa: E402

RANGE = (10.0, 0.25)  # degrees, metres per axis
SYNTHETIC_TEST = REPO / "data" / "synthetic_bench" / "2011_09_26" / "2011_09_26_drive_0012_sync"


def _contrast(c: float) -> Callable[[np.ndarray], np.ndarray]:
    def change(image: np.ndarray) -> np.ndarray:
        x = image.astype(np.float64)
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).mean()
        return np.clip(grey + (x - grey) * c, 0, 255).round().astype(np.uint8)
    return change


def _gamma(g: float) -> Callable[[np.ndarray], np.ndarray]:
    table = np.clip(255 * (np.arange(256) / 255) ** g, 0, 255).round().astype(np.uint8)
    return lambda image: table[image]


def _brightness(delta: int) -> Callable[[np.ndarray], np.ndarray]:
    return lambda image: np.clip(image.astype(np.int16) + delta, 0, 255).astype(np.uint8)


def _grey(image: np.ndarray) -> np.ndarray:
    return np.repeat(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)


# name → change of an H×W×3 uint8 RGB image at full size. Contrast ×0.45 gives the KITTI sample the synthetic
# drives' contrast (per-channel σ 87 → 39 of 255).
FLOOR = "brightness +2"
FLAT = "flat grey"  # no image at all: how much the estimate depends on the camera in the first place
VARIANTS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    FLOOR: _brightness(2),
    FLAT: lambda image: np.full_like(image, round(float(image.mean()))),
    "contrast ×0.45": _contrast(0.45),
    "contrast ×1.5": _contrast(1.5),
    "brightness −40": _brightness(-40),
    "gamma 1.5": _gamma(1.5),
    "blur σ 2 px": lambda image: cv2.GaussianBlur(image, (0, 0), 2.0),
    "grey": _grey,
}


class _Frames:
    """Frames in memory with the calibration of the source they came from (a FrameSource)."""

    def __init__(self, source, frames: list[Frame]) -> None:
        self.name, self.K, self.T_cam_velo, self.image_size = (source.name, source.K, source.T_cam_velo,
                                                               source.image_size)
        self.frames = frames

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Frame:
        return self.frames[index]


def _variant_rows(cascade: Cascade, source, indices: list[int], starts: list[np.ndarray],
                  label: str) -> dict[str, dict]:
    """variant → error and shift from the recorded images' estimate, means over ``starts``."""
    recorded = [source[i] for i in indices]
    T_gt = np.asarray(source.T_cam_velo, np.float64)
    T_inits = [T_gt @ transform_from_params(p) for p in starts]
    images = {"recorded": recorded} | {v: [replace(f, image=change(f.image)) for f in recorded]
                                       for v, change in VARIANTS.items()}
    rows = {}
    for v, frames in images.items():
        held = _Frames(source, frames)
        Ts = [estimate(cascade, held, T, list(range(len(held))), overlays=0, progress=False).T_final for T in T_inits]
        if v == "recorded":
            reference = Ts
        rows[v] = {"error": mean_of([pose_error_of(T, T_gt) for T in Ts]),
                   "error_from_own_calibration": pose_error_of(Ts[0], T_gt),
                   "shift_from_recorded": mean_of([pose_error_of(T, R) for T, R in zip(Ts, reference, strict=True)])}
        e, sh = rows[v]["error"], rows[v]["shift_from_recorded"]
        print(f"{label} {v:>15}: error {e['angle_deg']:5.2f}° / {100 * e['translation_m']:5.1f} cm, shift "
              f"{sh['angle_deg']:5.2f}° / {100 * sh['translation_m']:5.1f} cm", flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_cascades_argument(parser)
    parser.add_argument("--data", action="append", type=Path,
                        help="drive, sequence or own-rig folder whose calibration is the truth, repeatable (default: "
                        "the KITTI sample and data/synthetic_bench's held-out drive 0012 when it exists)")
    parser.add_argument("--frames", type=int, default=10, help="frames per drive, spread over it (default 10)")
    add_kitti_arguments(parser, "photometric", 8, "random starts in ±10° / ±0.25 m", min_passes=0)
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")
    cascades = named_cascades("bench_photometric", args.cascade)
    drives = args.data or [kitti_drive_or_exit("bench_photometric", args.root),
                           *([SYNTHETIC_TEST] if SYNTHETIC_TEST.is_dir() else [])]
    torch.set_num_threads(1)
    starts = uniform_starts(args.seed, args.passes, *RANGE)

    results: dict[str, dict] = {}
    for drive in drives:
        for name, path in cascades:
            cascade = Cascade.from_yaml(path)
            source = open_source(drive, crop=cascade.crop)
            n = min(args.frames, len(source))
            indices = np.linspace(0, len(source) - 1, n).round().astype(int).tolist()
            rows = _variant_rows(cascade, source, indices, starts, f"{source.name[-24:]:>24} {name:>12}")
            changes = [rows[v]["shift_from_recorded"] for v in VARIANTS if v not in (FLOOR, FLAT)]
            entry = results.setdefault(source.name, {"drive": str(drive), "frames": n, "cascades": {}})
            entry["cascades"][name] = {"cascade": path, "variants": rows, "floor": rows[FLOOR]["shift_from_recorded"],
                                       "flat": rows[FLAT]["shift_from_recorded"], "mean_shift": mean_of(changes)}

    result = {
        "benchmark": "photometric",
        "machine": machine_info(),
        "range": {"rotation_deg": RANGE[0], "translation_m": RANGE[1]},
        "passes": args.passes,
        "seed": args.seed,
        "floor": FLOOR,
        "flat": FLAT,
        "variants": list(VARIANTS),
        "drives": results,
    }
    path = write_result("photometric", result, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
