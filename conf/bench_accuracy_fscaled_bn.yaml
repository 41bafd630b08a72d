# A variant of `make bench-accuracy`: f by range (conf/bench_accuracy_fscaled.yaml) with BatchNorm after every
# convolution (conf/norm_batch.yaml), which keeps the RGB stream alive under the schedule's lr 1e-3. Run:
# .venv/bin/python bench/bench_accuracy.py --config conf/bench_accuracy_fscaled_bn.yaml --budget 0.5 --no-baselines
# (the result is bench/results/accuracy_fscaled_bn_budget0.5.json).
extends: conf/bench_accuracy_fscaled.yaml
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml]
out_dir: runs/bench_fscaled_bn
