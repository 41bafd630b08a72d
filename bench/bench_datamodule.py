"""DataModule throughput: training samples per second from ONE worker (frame read → φ → project → encode).

    .venv/bin/python bench/bench_datamodule.py          # writes bench/results/datamodule.json
    .venv/bin/python bench/bench_datamodule.py --quick

One core, the real KITTI sample (../shared/data) at the paper's size (crop 370×1224, scale 1, 5×5 densify)
and at the cpu_small size (scale 0.25, 3×3), with PNG decoding per sample (no frame cache), with the
in-memory cache, and with the cache and the photometric jitter (``data.photometric`` 1). A DataLoader with N
workers delivers about N × this rate, so the number of workers a training step of 300 samples/s needs is
ceil(300 / rate).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, summary, use_one_core, write_result  # noqa: E402

from regnet_pl.data.datamodule import CalibrationDataModule  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("REGNET_KITTI_SAMPLE", REPO.parent / "shared" / "data" / "kitti_raw_sample"))
DRIVE = "2011_09_26/2011_09_26_drive_unknown_sync"
TARGET_SAMPLES_PER_S = 300.0


def measure(scale: float, kernel: int, cache: bool, repeats: int, photometric: float = 0.0) -> dict:
    dm = CalibrationDataModule(root=str(SAMPLE), train=[DRIVE], crop=(370, 1224), scale=scale,
                               densify_kernel=kernel, normalization_samples=1, cache_frames=cache,
                               photometric=photometric)
    dm.setup("fit")
    data = dm.datasets["train"]
    for i in range(len(data)):  # warm-up (and fill the cache when enabled)
        data[i]
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        data[k % len(data)]
        times.append(time.perf_counter() - t0)
    stats = summary(times)
    rate = 1000.0 / stats["median_ms"]
    return {"scale": scale, "densify_kernel": kernel, "cache_frames": cache, "photometric": photometric,
            "input_size": list(dm.input_size),
            **stats, "samples_per_s_per_worker": rate,
            "workers_for_300_per_s": math.ceil(TARGET_SAMPLES_PER_S / rate)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    cpu = use_one_core()
    repeats = 20 if args.quick else 200
    rows = [measure(s, k, c, repeats, ph) for s, k in ((1.0, 5), (0.25, 3))
            for c, ph in ((False, 0.0), (True, 0.0), (True, 1.0))]
    result = {"machine": machine_info(), "pinned_cpu": cpu, "repeats": repeats, "rows": rows}
    path = write_result("datamodule", result, quick=args.quick)
    print(f"{'input':>10} {'cache':>6} {'jitter':>6} {'median ms':>10} {'samples/s':>10} {'workers for 300/s':>18}")
    for r in rows:
        print(f"{r['input_size'][0]}x{r['input_size'][1]:<5} {str(r['cache_frames']):>6} {r['photometric']:>6g} "
              f"{r['median_ms']:>10.2f} "
              f"{r['samples_per_s_per_worker']:>10.1f} {r['workers_for_300_per_s']:>18}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
