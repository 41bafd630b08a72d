# The paper's Fig. 4 study (Sec. IV-B): Euler angles + translation, quaternion + translation and dual
# quaternions, each normalised as in Sec. III-A (Euler: `euler_range`, in [-1, 1] without f; the quaternions'
# p times f = 100), trained alike; two seeds each so the spread
# between seeds shows which differences are real. seed_everything seeds the network's initialisation; the
# decalibrations drawn and the order of the samples follow data.seed, the same in every trial. Compare the runs in MLflow (`make ui`): experiment
# "representations", tick the trial runs, Compare, val/rotation_mae_deg; the parent run holds
# rotation_mae_vs_step.png (Fig. 4).
#   make sweep            (= regnet sweep --config sweeps/representations.yaml)
# CPU budget: 6 trials of 40 epochs x 10 steps on the synthetic drives. On KITTI, list
# conf/kitti_paper.yaml instead and raise trainer.max_epochs.
name: representations
fit:
  configs: [conf/synthetic.yaml, conf/cpu_small.yaml]
  overrides:
    model.f: 100.0
    trainer.max_epochs: 40
    trainer.log_every_n_steps: 5
objective:
  metric: val/rotation_mae_deg
  direction: minimize
n_trials: 6
timeout_s: 2400                # a shared, slower machine stops after 40 min; run again to resume
sampler: {type: grid}          # every point once; the last parameter varies fastest
pruner: {type: none}           # a comparison: every curve runs to the end
space:
  seed_everything: {choice: [0, 1]}
  model.representation: {choice: [euler_range, quaternion, dual_quaternion]}
