# A variant of `make bench-accuracy`: conf/bench_accuracy_fhalf_bn.yaml (f = 100 / max_rotation_deg, BatchNorm)
# with the last 20 % of each expert's steps in BatchNorm eval mode (conf/norm_eval.yaml); the same steps. Run:
# .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_fhalf_bn_eval.yaml --budget 0.5 --no-baselines
# (the result is bench/results/accuracy_fhalf_bn_eval_budget0.5.json).
# Measured at --budget 0.5 (EPYC, 84 min for training and the paper's protocol, 92 min in all): ±20° / ±1.5 m
# on the held-out drive 0.13° / 2.7 cm (per-axis means, median-filtered; 0.27° / 5.6 cm single-shot) against
# 0.07° / 7.9 cm without the eval-mode end: the paper's 0.28° / 6 cm met on synthetic data; the real KITTI sample
# stays at 1.2-2.1° / 32-36 cm (docs/accuracy.md).
extends: conf/bench_accuracy_fhalf_bn.yaml
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml]
out_dir: runs/bench_fhalf_bn_eval
