# conf/bench_finetune.yaml, the control arm of the fine-tune experiments, again with training seed 1 instead of 0
# (the training decalibrations and the sample order; every expert still starts from its checkpoint in
# runs/bench_accuracy). With its partner conf/bench_finetune_kitti_lidar_seed1.yaml it tells how much of the
# difference between the arms on the KITTI sample is the layout and how much the draw. Run:
#   .venv/bin/python bench/bench_accuracy.py --config conf/bench_finetune_seed1.yaml --no-baselines
# Measured when seed_everything also drew the training decalibrations; they now follow data.seed
# (DrawSampler, commit 2241222), so both are set.
extends: conf/bench_finetune.yaml
experts:
  e1: {seed_everything: 1, data.seed: 1}
  e2: {seed_everything: 1, data.seed: 1}
  e3: {seed_everything: 1, data.seed: 1}
  e4: {seed_everything: 1, data.seed: 1}
  e5: {seed_everything: 1, data.seed: 1}
out_dir: runs/bench_finetune_seed1
tracking_uri: sqlite:///runs/bench_finetune_seed1/mlflow.db
