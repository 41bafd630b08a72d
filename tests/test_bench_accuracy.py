"""bench/bench_accuracy.py's bookkeeping (the run itself takes hours): the headline row of an evaluation with
the camera-dependence check and the live stream channels, its summary line, and the training time an
``--skip-training`` run keeps."""

from __future__ import annotations

import json
from pathlib import Path

from regnet_pl.cascade import Cascade
from regnet_pl.evaluation import evaluate

REPO = Path(__file__).resolve().parents[1]
CSV = REPO / "conf" / "perturbations" / "synthetic_test_20deg_1.5m.csv"


def test_headline_keeps_the_camera_dependence_and_the_summary_prints_it(
        smoke_expert_ckpt, tiny_synthetic_root, tmp_path, load_bench):
    bench = load_bench("bench_accuracy")
    cascade_file = tmp_path / "cascade.yaml"
    cascade_file.write_text(f"name: smoke\nexperts: [{smoke_expert_ckpt}]\n")
    res = evaluate(Cascade.from_yaml(cascade_file), cascade_file,
                   [str(tiny_synthetic_root / "2011_09_26/2011_09_26_drive_0001_sync")], CSV, passes=2,
                   batch_size=2, tracking_uri=None, progress=False, swap_images=True)
    row = bench.headline(res)
    dep = res["image_swap"]["camera_dependence"]
    assert row["camera_dependence"]["filtered"] == {c: v["ratio"] for c, v in dep["filtered"].items()}
    assert row["camera_dependence"]["single"]["y_m"] == dep["single"]["y_m"]["ratio"]
    (live,) = res["live_channels"]
    assert row["live_channels"] == {live["name"]: {"rgb": live["rgb"], "depth": live["depth"]}}

    result = {"budget": {"fraction": 1, "total_steps": 8, "steps": {"e1": 8}}, "target_met": False,
              "paper": bench.PAPER, "evaluations": {"cascade/synthetic/20deg_1.5m": row}}
    line = load_bench("summary").accuracy(result)[1]
    # regression: the filtered ratios alone were printed, and read as single-shot in the README
    for mode, label in (("single", "single-shot"), ("filtered", "filtered")):
        assert f"another frame's image / own, per axis, {label}: roll {dep[mode]['roll_deg']['ratio']:.3f}" in line
    assert f"live RGB / depth channels per stage: {live['name']} {live['rgb']:.0%} / {live['depth']:.0%}" in line


def test_skip_training_keeps_the_training_time_of_the_same_config_and_steps(tmp_path, load_bench):
    bench = load_bench("bench_accuracy")
    result = {"config": "/r/conf/bench_accuracy.yaml", "budget": {"steps": {"e1": 10, "e2": 5}}}
    previous = tmp_path / "accuracy.json"
    previous.write_text(json.dumps({"config": "/r/conf/bench_accuracy.yaml", "budget": {
        "steps": {"e1": 10, "e2": 5}, "wall_s_synthetic_training_and_paper_protocol": 4082.9}}))
    assert bench._previous_training_time(previous, result) == 4082.9
    other_steps = {"config": result["config"], "budget": {"steps": {"e1": 20, "e2": 10}}}
    assert bench._previous_training_time(previous, other_steps) is None
    assert bench._previous_training_time(tmp_path / "missing.json", result) is None
    previous.write_text("{truncated")
    assert bench._previous_training_time(previous, result) is None


def test_a_variant_config_records_under_its_own_name_and_never_overwrites_the_reference(load_bench):
    bench = load_bench("bench_accuracy")
    conf = REPO / "conf"
    assert bench.result_name(conf / "bench_accuracy.yaml", 1.0) == "accuracy"
    assert bench.result_name(conf / "bench_accuracy.yaml", 0.5) == "accuracy_budget0.5"
    assert bench.result_name(conf / "bench_accuracy_fscaled.yaml", 1.0) == "accuracy_fscaled"
    assert bench.result_name(conf / "bench_accuracy_fscaled.yaml", 0.25) == "accuracy_fscaled_budget0.25"
    summary = load_bench("summary")
    result = {"config": "/elsewhere/conf/bench_accuracy_fscaled.yaml", "target_met": False, "paper": bench.PAPER,
              "budget": {"fraction": 0.5, "total_steps": 8, "steps": {"e1": 8}}, "evaluations": {}}
    assert summary.accuracy(result)[0].startswith("budget 0.5 × conf/bench_accuracy_fscaled.yaml: 8 steps")


def test_regression_the_training_seeds_are_read_from_the_experts_not_assumed_zero(tmp_path, load_bench):
    bench = load_bench("bench_accuracy")
    for name, text in {"e1_20deg_1.5m": "seed_everything: 3\nmodel: {}\ndata: {seed: 1}\n",
                       "e2_10deg_1.0m": "seed_everything: true\ndata: 4\n", "e3_5deg_0.5m": ""}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.yaml").write_text(text)
    assert bench.training_seeds(tmp_path) == {"e1_20deg_1.5m": 3, "e2_10deg_1.0m": None, "e3_5deg_0.5m": None}
    assert bench.training_seeds(tmp_path, "data.seed") == {"e1_20deg_1.5m": 1, "e2_10deg_1.0m": None,
                                                          "e3_5deg_0.5m": None}
    assert bench.training_seeds(tmp_path / "missing") == {}
    summary = load_bench("summary")
    assert summary._training_seed({"training": {"e1": 1, "e2": 1}}) == ", training seed 1"
    assert summary._training_seed({"training": {"e1": 1, "e2": 2}}) == ", training seed e1 1, e2 2"
    assert summary._training_seed({"training": 0}) == ", training seed 0"
    assert summary._training_seed({"training": {}}) == summary._training_seed({}) == ""
    assert summary._training_seed({"training": {"e1": 1}, "draws": {"e1": 0}}) == ", training seed 1, draw seed 0"
    # regression: an expert without an integer seed printed as "e2 None"
    assert summary._training_seed({"training": {"e1": 1, "e2": None}}) == ", training seed e1 1, e2 unset"
    assert summary._training_seed({"training": {"e1": None}}) == ", training seed unset"


def test_the_default_bench_is_the_measured_recipe_at_its_budget_with_a_longer_eval_phase_for_e5(monkeypatch):
    """`make bench-accuracy`'s config says it is the f-halved, BatchNorm, eval-mode-end bench at --budget 0.5
    (the run that met the paper on synthetic data) with e5 half in eval mode; a change to either file that
    breaks that claim must show here, not in a 90-minute run."""
    from regnet_pl.demo import load_settings

    monkeypatch.chdir(REPO)  # extends and fit_configs are relative to the repository root
    default = load_settings(REPO / "conf" / "bench_accuracy.yaml")
    measured = load_settings(REPO / "conf" / "bench_accuracy_fhalf_bn_eval.yaml")
    assert {k: v for k, v in default.items() if k not in ("experts", "out_dir")} == \
        {k: v for k, v in measured.items() if k not in ("experts", "out_dir")}
    assert {"conf/norm_batch.yaml", "conf/norm_eval.yaml"} <= set(default["fit_configs"])
    for name, over in measured["experts"].items():
        expected = {**over, "trainer.max_steps": over["trainer.max_steps"] // 2}
        if name == "e5":
            expected["model.norm_eval_fraction"] = 0.5
        assert default["experts"][name] == expected, name
    assert default["out_dir"] != measured["out_dir"]
