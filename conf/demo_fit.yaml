# Training overrides of `regnet demo` (`make demo`), composed after conf/synthetic.yaml and conf/cpu_small.yaml:
# a short CPU schedule by steps (not epochs) with validation every `val_check_interval` steps.
model:
  lr: 1.0e-3        # measured on e1 (1000 steps, batch 8): 1e-3 learns z and the rotation a little faster than 3e-4
  # the demo's warm-started schedule and learning rates (conf/demo.yaml) were tuned with Xavier (PyTorch's Glorot;
  # the paper's Caffe Xavier is caffe_xavier, models/nin.py); with the
  # default Kaiming init the same schedule ends at 3.18° / 125 cm (median-filtered, drive 0004) and the
  # angle rises at e4 and e5, against 2.21° / 123 cm falling at every stage with Xavier
  init: xavier
data:
  num_workers: 1    # data loading (the larger part of a step) in a 1-thread worker, the model in the main process
  persistent_workers: true
  # each expert draws its validation decalibrations from the seed in its own range, in memory: no CSV
  # files beside the demo's data
  val_perturbations: null
  test_perturbations: null
  # validation also runs with every frame's camera image swapped for another frame's and logs
  # val/camera_ratio_rotation and val/camera_ratio_translation (swapped / own MAE): 1.0 = the camera is unused
  val_swap_images: true
trainer:
  max_epochs: -1
  max_steps: 500
  val_check_interval: 200
  callbacks:
    # validation and checkpoints use an exponential moving average of the weights (window ~100 steps):
    # on e1 (1200 steps) val/loss 50.8 with it against 62.0 without, about what 3000 plain steps reach
    - class_path: lightning.pytorch.callbacks.EMAWeightAveraging
      init_args:
        decay: 0.99
  check_val_every_n_epoch: null
  log_every_n_steps: 10
  enable_model_summary: false
