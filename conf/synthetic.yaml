# The project's default data config (give it with --config): synthetic drives in the KITTI raw layout, written by
#   regnet synth --out data/synthetic --drives 4 --frames 40 --seed 0
# Point data.root (and the drive lists) at a real KITTI raw folder to train on KITTI instead.
seed_everything: 0
model:
  representation: dual_quaternion
  f: 100.0
  max_rotation_deg: 20.0
  max_translation_m: 1.5
data:
  root: data/synthetic
  train: ["2011_09_26/2011_09_26_drive_000[12]_sync"]
  val: ["2011_09_26/2011_09_26_drive_0003_sync"]
  test: ["2011_09_26/2011_09_26_drive_0004_sync"]
  crop: [370, 1224]
  val_perturbations: "{root}/val_{max_rotation_deg}deg_{max_translation_m}m.csv"   # beside the drives they are for
  test_perturbations: "{root}/test_{max_rotation_deg}deg_{max_translation_m}m.csv"
trainer:
  max_epochs: 10
  log_every_n_steps: 10
