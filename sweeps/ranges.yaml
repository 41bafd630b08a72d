# The paper's expert ranges (Sec. IV-C): one dual-quaternion expert per decalibration range, 20°/1.5 m down to
# 1°/0.1 m. Each range validates on fixed draws from its own range (data.seed), so compare, in MLflow, each
# expert's worst per-axis error (val/roll_deg … val/z_m) with the next smaller range: the paper picks every
# range from the worst MAE of the expert trained on the next larger one. Minimising the rotation MAE across
# ranges is not the point (smaller ranges always score lower); the grid simply runs all five.
#   make sweep SWEEP=sweeps/ranges.yaml
name: ranges
fit:
  configs: [conf/synthetic.yaml, conf/cpu_small.yaml]
  overrides:
    model.representation: dual_quaternion
    trainer.max_epochs: 40
    trainer.log_every_n_steps: 5
objective:
  metric: val/rotation_mae_deg
  direction: minimize
n_trials: 5
timeout_s: 2400                # a shared, slower machine stops after 40 min; run again to resume
sampler: {type: grid}
pruner: {type: none}           # errors of different ranges are not comparable
space:
  range: {choice: [[20, 1.5], [10, 1.0], [5, 0.5], [2, 0.2], [1, 0.1]]}
