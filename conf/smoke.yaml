# A few steps end to end on a tiny synthetic set (tests, CI): tiny network and input, no real learning.
#   regnet synth --out data/smoke --drives 2 --frames 4 --seed 0 --preset tiny
#   lightning fit --config conf/smoke.yaml
seed_everything: 0
model:
  representation: dual_quaternion
  max_rotation_deg: 20.0
  max_translation_m: 1.5
  width: 0.125
  lr: 1.0e-4
data:
  root: data/smoke
  train: ["2011_09_26/2011_09_26_drive_0001_sync"]
  val: ["2011_09_26/2011_09_26_drive_0002_sync"]
  test: ["2011_09_26/2011_09_26_drive_0002_sync"]
  crop: [370, 1224]
  scale: 0.2
  densify_kernel: 3
  batch_size: 2
  normalization_samples: 4
checkpoint:
  dirpath: runs/smoke/checkpoints
trainer:
  max_steps: 4
  log_every_n_steps: 1
  limit_val_batches: 2
  limit_test_batches: 2
  num_sanity_val_steps: 0
  enable_model_summary: false
