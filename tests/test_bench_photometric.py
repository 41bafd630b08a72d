"""bench/bench_photometric.py: a cascade's estimates on the KITTI sample under photometric changes, written and
summarised."""

from __future__ import annotations

import json

import numpy as np


def test_estimates_under_photometric_changes_are_written_and_summarised(load_bench, kitti_sample_root,
                                                                         smoke_expert_ckpt, tmp_path):
    bench = load_bench("bench_photometric")
    cascade = tmp_path / "cascade.yaml"
    cascade.write_text(f"name: smoke\nexperts:\n  - {smoke_expert_ckpt}\n")
    out = tmp_path / "photometric.json"
    drive = next((kitti_sample_root / "2011_09_26").glob("*_sync"))
    assert bench.main(["--cascade", f"smoke={cascade}", "--data", str(drive), "--frames", "4", "--passes", "1",
                       "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    (entry,) = result["drives"].values()
    assert entry["frames"] == 4
    rows = entry["cascades"]["smoke"]["variants"]
    assert list(rows) == ["recorded", *bench.VARIANTS]
    assert rows["recorded"]["shift_from_recorded"] == {"angle_deg": 0.0, "translation_m": 0.0}
    shifts = [rows[v]["shift_from_recorded"]["translation_m"] for v in bench.VARIANTS]
    assert np.all(np.isfinite(shifts)) and max(shifts) > 0  # an untrained expert reads the image's statistics
    assert entry["cascades"]["smoke"]["floor"] == rows[bench.FLOOR]["shift_from_recorded"]
    assert entry["cascades"]["smoke"]["flat"] == rows[bench.FLAT]["shift_from_recorded"]
    lines = load_bench("summary").photometric(result)
    assert len(lines) == 2 and ", smoke: recorded" in lines[1]


def test_variants_keep_the_image_format(load_bench):
    image = np.random.default_rng(0).integers(0, 256, (8, 10, 3), dtype=np.uint8)
    for name, change in load_bench("bench_photometric").VARIANTS.items():
        out = change(image)
        assert out.shape == image.shape and out.dtype == np.uint8 and not np.array_equal(out, image), name
