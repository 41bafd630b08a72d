# A variant of `make bench-accuracy`: f by range (conf/bench_accuracy_fscaled.yaml) with BatchNorm after every
# convolution (conf/norm_batch.yaml), which keeps the RGB stream alive under the schedule's lr 1e-3. Run:
# .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_fscaled_bn.yaml --budget 0.5 --no-baselines
# (the result is bench/results/accuracy_fscaled_bn_budget0.5.json).
# Measured at --budget 0.5 (EPYC, 102 min for training and the paper's protocol, 114 min in all): ±20° / ±1.5 m
# on the held-out drive 0.15° / 8.5 cm (per-axis means, median-filtered) against 0.11° / 21.5 cm without
# BatchNorm, x 50 → 16 cm; y now comes from the camera (docs/accuracy.md).
extends: conf/bench_accuracy_fscaled.yaml
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml]
out_dir: runs/bench_fscaled_bn
