# The paper's settings (Schneider et al. 2017, Sec. III-D, IV-A): KITTI raw, train on 2011_09_26 except
# drives 0005/0070, validate on those, test on 2011_09_30 drive 0028; dual quaternions, f = 100,
# Adam lr 1e-5 (betas 0.9/0.999, eps 1e-8), batch size 1, 3 M iterations, first expert 20° / 1.5 m.
# Set data.root to your KITTI raw folder (the one holding 2011_09_26/, 2011_09_30/).
# Two differences from the paper, both a flag away: it starts the RGB stream from NiN ImageNet weights, which
# regnet-pl never downloads (`--model.rgb_weights FILE`, docs/pretrained.md), and initialises the rest with
# Caffe's Xavier (`--model.init caffe_xavier`); here both streams start from the project's Kaiming default,
# because with PyTorch's Xavier (`xavier`) from-scratch experts stayed at the constant prediction's loss for
# hundreds of steps; Caffe's shrinks the signal at init too, though an 800-step e4 learned as fast with it as with
# Kaiming (models/nin.py). Where the paper does not say (its Fig. 2 is not in the text), regnet-pl chose: the
# matching and FC layout, fc2's bias starting at "no decalibration", the ReLU after the last convolution, q's
# scale, the 1224×370 crop, min_depth 1 m, the 5×5 densify window and the best val/loss checkpoint: README,
# "Deviations from the paper".
seed_everything: 0
model:
  representation: dual_quaternion
  f: 100.0
  max_rotation_deg: 20.0
  max_translation_m: 1.5
  width: 1.0
  lr: 1.0e-5
data:
  root: /data/kitti_raw
  split: conf/splits/kitti_paper.yaml
  crop: [370, 1224]   # the smallest KITTI raw size (2011_09_30 is 1226×370), so all dates share one input
  scale: 1.0
  batch_size: 1
  num_workers: 6
  pin_memory: true
  persistent_workers: true
  # validation draws per expert range, written on first use; the test protocol's CSVs are in conf/perturbations/
  val_perturbations: runs/kitti_val_{max_rotation_deg}deg_{max_translation_m}m.csv
  test_perturbations: runs/kitti_test_{max_rotation_deg}deg_{max_translation_m}m.csv
trainer:
  max_steps: 3000000
  val_check_interval: 20000
  check_val_every_n_epoch: null
