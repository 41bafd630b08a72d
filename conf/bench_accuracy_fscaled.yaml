# A variant of the paper-recipe bench (conf/bench_accuracy_paper.yaml, everything else unchanged): the factor f on the
# rotational part scaled with each expert's range, f = 200 / max_rotation_deg (10, 20, 40, 100, 200), instead
# of the paper's f = 100 for all five. Translation is normalised by each expert's range and rotation is not, so
# one f weighs the rotation ~17× the translation at ±20° and less at ±1°; this keeps the balance the same in
# every expert. Run: .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_fscaled.yaml
# (--budget 0.5 for half the steps); the result is bench/results/accuracy_fscaled[_budget0.5].json.
# Measured at --budget 0.5 (EPYC, 80 min for training and the paper's protocol): ±20° / ±1.5 m on the held-out
# drive 0.11° / 21.5 cm (per-axis means, median-filtered) against 0.25° / 46.3 cm with f = 100, y 66 → 14 cm;
# worse on the real KITTI sample's z (docs/accuracy.md).
extends: conf/bench_accuracy_paper.yaml
experts:
  e1: {model.f: 10.0}
  e2: {model.f: 20.0}
  e3: {model.f: 40.0}
  e4: {model.f: 100.0}
  e5: {model.f: 200.0}
out_dir: runs/bench_fscaled
