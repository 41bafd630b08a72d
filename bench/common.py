"""Helpers shared by the bench/ scripts: the machine a number came from, timing, atomic JSON results."""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

from regnet_pl.data.files import atomic_write_text
from regnet_pl.tracking import provenance

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]


def kitti_sample_root(arg: str | None = None) -> Path | None:
    """The KITTI raw sample root (holding ``2011_09_26/``): ``arg``, else $REGNET_KITTI_SAMPLE, else
    ../shared/data/kitti_raw_sample; None when the default holds none. A location given (``arg`` or the
    variable) that holds none stops the bench, naming it: another sample was measured without a word."""
    given = [(arg, "--root"), (os.environ.get("REGNET_KITTI_SAMPLE"), "$REGNET_KITTI_SAMPLE")]
    for path, where in given:
        if path:
            if not (Path(path) / "2011_09_26" / "calib_cam_to_cam.txt").is_file():
                sys.exit(f"{Path(sys.argv[0]).stem}: {where} {path} holds no KITTI raw sample (expected "
                         f"{Path(path) / '2011_09_26' / 'calib_cam_to_cam.txt'})")
            return Path(path)
    default = REPO.parent / "shared" / "data" / "kitti_raw_sample"
    return default if (default / "2011_09_26" / "calib_cam_to_cam.txt").is_file() else None


def kitti_sample_drive(arg: str | None = None) -> Path | None:
    """The sample's drive folder (``2011_09_26/2011_09_26_drive_*_sync``), or None (see :func:`kitti_sample_root`)."""
    root = kitti_sample_root(arg)
    drives = sorted((root / "2011_09_26").glob("2011_09_26_drive_*_sync")) if root else []
    return drives[0] if drives else None


def add_kitti_arguments(parser: argparse.ArgumentParser, result: str, passes: int, passes_help: str,
                        min_passes: int = 1) -> None:
    """--root, --passes (at least ``min_passes``), --seed and --out of a bench on the KITTI sample that writes
    bench/results/<result>.json."""
    def count(text: str) -> int:
        n = int(text)
        if n < min_passes:
            raise argparse.ArgumentTypeError(f"must be >= {min_passes}, got {n}")
        return n
    parser.add_argument("--root", help="KITTI raw sample root (default: ../shared/data/kitti_raw_sample)")
    parser.add_argument("--passes", type=count, default=passes, help=f"{passes_help} (default {passes})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help=f"result file (default bench/results/{result}.json)")


def kitti_drive_or_exit(bench: str, root: str | None) -> Path:
    """:func:`kitti_sample_drive`, or exit naming where it was looked for."""
    drive = kitti_sample_drive(root)
    if drive is None:
        sys.exit(f"{bench}: no KITTI raw sample (--root, $REGNET_KITTI_SAMPLE or ../shared/data); pass --root")
    return drive


def cascade_file_or_exit(bench: str, path: str) -> str:
    """``path`` if it is a file, else exit naming the command that trains the default cascade."""
    if not Path(path).is_file():
        sys.exit(f"{bench}: {path}: no such cascade file (run `make bench-accuracy` or pass --cascade)")
    return path


def cpu_model() -> str:
    """The CPU's marketing name (Linux /proc/cpuinfo, else platform.processor())."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """Where a number came from: CPU, cores usable by this process, library versions, torch threads."""
    import numpy as np
    import torch

    info = {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_allowed": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "numpy": np.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }
    try:
        import cv2

        info["opencv"] = cv2.__version__
        info["opencv_threads"] = cv2.getNumThreads()
    except ImportError:
        pass
    return info


def use_one_core() -> int:
    """Pin this process to one CPU and make torch and OpenCV single-threaded; returns that CPU.

    BLAS threads of NumPy must be limited before NumPy is imported: set OMP_NUM_THREADS /
    OPENBLAS_NUM_THREADS / MKL_NUM_THREADS = 1 at the top of the script (see bench_projection.py).
    """
    import torch

    cpu = max(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else -1
    if cpu >= 0:
        os.sched_setaffinity(0, {cpu})
    torch.set_num_threads(1)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass
    return cpu


def summary(seconds: list[float]) -> dict:
    """Median, 10th/90th percentile and minimum of per-call times, in milliseconds."""
    q = statistics.quantiles(seconds, n=10) if len(seconds) >= 2 else [seconds[0]] * 9
    return {
        "median_ms": statistics.median(seconds) * 1e3,
        "p10_ms": q[0] * 1e3,
        "p90_ms": q[-1] * 1e3,
        "min_ms": min(seconds) * 1e3,
        "runs": len(seconds),
    }


def time_interleaved(fns: dict[str, Callable[[], object]], repeats: int,
                     warmup: int) -> dict[str, list[float]]:
    """Seconds per call of each function, calling them in turn (a, b, c, a, b, c, …).

    Interleaving makes a ratio of medians robust to the load of a shared machine changing over time.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return times


def write_result(name: str, result: dict, path: Path | None = None, quick: bool = False) -> Path:
    """Write ``bench/results/<name>.json`` (or ``path``) atomically (temp file + rename), with the
    :func:`~regnet_pl.tracking.provenance` of the code that measured it; returns its path.

    A ``quick`` (smoke) run goes to ``<name>_quick.json``, which git and ``summary.py`` ignore: it must not
    replace the measured result that the README quotes."""
    path = path or RESULTS / f"{name}{'_quick' if quick else ''}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, json.dumps({**result, "provenance": provenance()}, indent=2, sort_keys=False,
                                              default=str) + "\n")


DEFAULT_CASCADE = "runs/bench_accuracy/offline.yaml"  # what `make bench-accuracy` trains


def add_cascades_argument(parser: argparse.ArgumentParser) -> None:
    """--cascade [NAME=]FILE, repeatable; read back with :func:`named_cascades`."""
    parser.add_argument("--cascade", action="append",
                        help=f"[NAME=]cascade file, repeatable (default: {DEFAULT_CASCADE}, which `make "
                        "bench-accuracy` trains)")


def named_cascades(bench: str, specs: list[str] | None) -> list[tuple[str, str]]:
    """(name, existing cascade file) per --cascade [NAME=]FILE; a bare FILE is named after its folder."""
    out = []
    for spec in specs or [DEFAULT_CASCADE]:
        name, sep, path = spec.partition("=")
        name, path = (name, path) if sep else (Path(spec).parent.name, spec)
        out.append((name, cascade_file_or_exit(bench, path)))
    return out


def uniform_starts(seed: int, passes: int, rotation_deg: float, translation_m: float) -> list:
    """The zero decalibration, then ``passes`` φ drawn uniformly in ±rotation_deg / ±translation_m per axis."""
    import numpy as np

    rng = np.random.default_rng(seed)
    return [np.zeros(6)] + [np.concatenate([rng.uniform(-rotation_deg, rotation_deg, 3),
                                            rng.uniform(-translation_m, translation_m, 3)]) for _ in range(passes)]


def pose_error_of(T, T_ref) -> dict[str, float]:
    """Geodesic angle (degrees) and translation norm (metres) between two 4×4 float64 NumPy transforms."""
    import torch

    from regnet_pl.geometry import pose_error

    e = pose_error(torch.from_numpy(T), torch.from_numpy(T_ref))
    return {"angle_deg": float(e["angle_deg"]), "translation_m": float(e["translation_m"])}


def mean_of(rows: list[dict[str, float]]) -> dict[str, float]:
    """Key by key mean of dicts of numbers."""
    import numpy as np

    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
