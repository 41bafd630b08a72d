"""bench/bench_alignment.py: the alignment check's verdicts against the truth, written and summarised."""

from __future__ import annotations

import json


def test_the_check_is_measured_against_the_truth_and_summarised(load_bench, kitti_sample_root, smoke_expert_ckpt,
                                                                 tmp_path):
    # the 4-step smoke expert does not calibrate, so its verdicts are whatever they are; the controls (no cascade)
    # are the check's own: on real frames it must call a good cascade's estimates from a far start better
    bench = load_bench("bench_alignment")
    cascade = tmp_path / "cascade.yaml"
    cascade.write_text(f"name: smoke\nexperts:\n  - {smoke_expert_ckpt}\n")
    out = tmp_path / "alignment.json"
    assert bench.main(["--cascade", str(cascade), "--root", str(kitti_sample_root), "--passes", "2",
                       "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    runs = result["cascade_runs"]
    assert list(runs) == ["own calibration", "±1° / ±0.1 m", "±5° / ±0.25 m", "±10° / ±0.25 m", "±20° / ±1.5 m"]
    assert [len(r["cases"]) for r in runs.values()] == [1, 2, 2, 2, 2]
    for r in [*runs.values(), *result["controls"].values()]:
        assert sum(n for outcomes in r["tally"].values() for n in outcomes.values()) == len(r["cases"])
    assert list(result["controls"]) == [name for name, _, _ in bench.CONTROLS]
    # a good cascade's estimates (within ±0.5° / ±5 cm per axis) from ±10° / ±0.25 m: always called better
    assert result["controls"]["±10° / ±0.25 m to ±0.5° / ±5 cm"]["tally"] == {"better": {"both improved": 2}}
    rows = load_bench("summary").alignment(result)
    assert len(rows) == 1 + 5 + 4 and "own calibration (1 starts)" in rows[1]


def test_another_cascade_does_not_replace_the_reference_result_regression(load_bench):
    """`bench_alignment.py --cascade runs/demo/offline.yaml` wrote bench/results/alignment.json, the counts the
    README quotes for the bench-accuracy cascade."""
    bench = load_bench("bench_alignment")
    assert bench.result_name("runs/bench_accuracy/offline.yaml") == "alignment"
    assert bench.result_name(str(bench.REPO / "runs/bench_accuracy/offline.yaml")) == "alignment"
    assert bench.result_name("runs/demo/offline.yaml") == "alignment_demo"
