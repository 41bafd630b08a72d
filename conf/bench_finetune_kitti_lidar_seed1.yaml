# conf/bench_finetune_kitti_lidar.yaml, the matched-layout arm, again with training seed 1 instead of 0: the same
# draws as its control, conf/bench_finetune_seed1.yaml. Run:
#   .venv/bin/python bench/bench_accuracy.py --config conf/bench_finetune_kitti_lidar_seed1.yaml --no-baselines
# Measured when seed_everything also drew the training decalibrations; they now follow data.seed
# (DrawSampler, commit 2241222), so both are set.
extends: conf/bench_finetune_kitti_lidar.yaml
experts:
  e1: {seed_everything: 1, data.seed: 1}
  e2: {seed_everything: 1, data.seed: 1}
  e3: {seed_everything: 1, data.seed: 1}
  e4: {seed_everything: 1, data.seed: 1}
  e5: {seed_everything: 1, data.seed: 1}
out_dir: runs/bench_finetune_kitti_lidar_seed1
tracking_uri: sqlite:///runs/bench_finetune_kitti_lidar_seed1/mlflow.db
