# A tiny study for tests and CI: every kind of parameter, seconds per trial on the tiny synthetic set.
#   regnet synth --out data/smoke --drives 2 --frames 4 --seed 0 --preset tiny
#   regnet sweep --config sweeps/smoke.yaml
name: smoke
fit:
  configs: [conf/smoke.yaml]
  overrides:
    trainer.max_steps: -1          # conf/smoke.yaml stops after 4 steps, before any validation
    trainer.max_epochs: 2
    trainer.limit_train_batches: 2
    trainer.limit_val_batches: 1
    trainer.log_every_n_steps: 1
    progress_bar.refresh_rate: 0
    checkpoint.save_last: false
objective:
  metric: val/rotation_mae_deg
  direction: minimize
n_trials: 3
sampler: {type: random, seed: 2}   # seed 2 draws two representations and both ranges
pruner: {type: median, n_startup_trials: 2, n_warmup_steps: 1}
space:
  model.representation: {choice: [euler, quaternion, dual_quaternion]}
  model.f: {log_uniform: [10.0, 1000.0]}
  model.lr: {log_uniform: [1.0e-5, 1.0e-3]}
  model.width: {choice: [0.125]}
  range: {choice: [[20, 1.5], [10, 1.0]]}
