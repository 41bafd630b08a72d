"""bench/bench_lidar.py: a cascade's estimates on the same drives scanned by other LiDAR layouts, written and
summarised."""

from __future__ import annotations

import json

import numpy as np


def test_estimates_under_other_lidar_layouts_are_written_and_summarised(load_bench, kitti_sample_root,
                                                                        smoke_expert_ckpt, tmp_path):
    bench = load_bench("bench_lidar")
    cascade = tmp_path / "cascade.yaml"
    cascade.write_text(f"name: smoke\nexperts:\n  - {smoke_expert_ckpt}\n")
    out = tmp_path / "lidar.json"
    assert bench.main(["--cascade", f"smoke={cascade}", "--drives", "1", "--frames", "1", "--passes", "0",
                       "--data-dir", str(tmp_path / "drives"), "--root", str(kitti_sample_root),
                       "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    rows = result["cascades"]["smoke"]["conditions"]
    assert list(rows) == [*bench.CONDITIONS, "kitti_sample"]
    for condition, (_, traffic, ref) in bench.CONDITIONS.items():
        assert rows[condition].get("shift_from") == ref
        if ref is None:
            continue
        assert np.isfinite(rows[condition]["shift"]["translation_m"]) and rows[condition]["shift"]["translation_m"] > 0
        # the same streets and images as the reference condition; only the scans differ
        a, b = (tmp_path / "drives" / "{}_{}".format(*bench.CONDITIONS[x][:2]) / "2011_09_26"
                / "2011_09_26_drive_0001_sync" for x in (ref, condition))
        png, scan = "image_02/data/0000000000.png", "velodyne_points/data/0000000000.bin"
        assert (a / png).read_bytes() == (b / png).read_bytes()
        assert (a / scan).read_bytes() != (b / scan).read_bytes()
        assert json.loads((b / "synthetic.json").read_text())["traffic"] == traffic
    assert "shift" not in rows["kitti_sample"]
    lines = load_bench("summary").lidar(result)
    assert len(lines) == 2 and lines[1].startswith("smoke: hdl64e ")
    assert "hdl64e, heavy traffic" in lines[1] and "kitti_sample" in lines[1]


def test_camera_position_of_a_known_transform(load_bench):
    bench = load_bench("bench_lidar")
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]  # LiDAR x forward → camera z forward
    T[:3, 3] = [0.0, -0.08, -0.27]  # KITTI-like: the camera 27 cm ahead of the LiDAR and 8 cm below
    np.testing.assert_allclose(bench.camera_in_lidar(T), [0.27, 0.0, -0.08], atol=1e-12)
