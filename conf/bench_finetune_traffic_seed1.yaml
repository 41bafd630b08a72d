# conf/bench_finetune_traffic.yaml, the heavy-traffic arm, again: with training seed 1 (the draws of its control,
# conf/bench_finetune_seed1.yaml) and on heavy traffic written by the fixed generator (no overlapping lorries),
# in a folder of its own, since the first run's folder holds the traffic of commit 2c50343. Run:
#   .venv/bin/python bench/bench_accuracy.py --config conf/bench_finetune_traffic_seed1.yaml --no-baselines
# Measured when seed_everything also drew the training decalibrations; they now follow data.seed
# (DrawSampler, commit 2241222), so both are set.
extends: conf/bench_finetune_traffic.yaml
synthetic:
  out: data/synthetic_bench_traffic_seed1
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml, conf/bench_finetune_fit.yaml,
              conf/bench_finetune_traffic_seed1_data.yaml]
experts:
  e1: {seed_everything: 1, data.seed: 1}
  e2: {seed_everything: 1, data.seed: 1}
  e3: {seed_everything: 1, data.seed: 1}
  e4: {seed_everything: 1, data.seed: 1}
  e5: {seed_everything: 1, data.seed: 1}
out_dir: runs/bench_finetune_traffic_seed1
tracking_uri: sqlite:///runs/bench_finetune_traffic_seed1/mlflow.db
