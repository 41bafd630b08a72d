# A variant of `make bench-accuracy`: conf/bench_accuracy_fscaled_bn.yaml with f halved, f = 100 / max_rotation_deg
# (5, 10, 20, 50, 100). The dual-quaternion head regresses f·sin(θ/2) per rotation axis, so at
# f = 200 / max_rotation_deg the rotational targets span ±1.75 against the translational ±1 (the loss weighs
# rotation ~3× in variance); at f = 100 / max_rotation_deg both span about ±1. Run:
# .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_fhalf_bn.yaml --budget 0.5 --no-baselines
# (the result is bench/results/accuracy_fhalf_bn_budget0.5.json).
# Measured at --budget 0.5 (EPYC, 94 min for training and the paper's protocol, 105 min in all): ±20° / ±1.5 m
# on the held-out drive 0.07° / 7.9 cm (per-axis means, median-filtered) against 0.15° / 8.5 cm with f by range;
# worse on the real KITTI sample (docs/accuracy.md).
extends: conf/bench_accuracy_fscaled_bn.yaml
experts:
  e1: {model.f: 5.0}
  e2: {model.f: 10.0}
  e3: {model.f: 20.0}
  e4: {model.f: 50.0}
  e5: {model.f: 100.0}
out_dir: runs/bench_fhalf_bn
