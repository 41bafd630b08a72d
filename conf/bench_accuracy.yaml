# `make bench-accuracy` (bench/bench_accuracy.py): the five experts trained under a fixed step budget on the
# synthetic drives of conf/bench_accuracy_paper.yaml (the paper's recipe), with the three changes that the bench
# variants found to meet the paper's 0.28° / 6 cm on held-out synthetic drives (docs/accuracy.md):
# - f = 100 / max_rotation_deg per expert (5, 10, 20, 50, 100) instead of 100 in all five, so that the rotational
#   and translational targets both span about ±1 (conf/bench_accuracy_fhalf_bn.yaml);
# - BatchNorm between every convolution and its ReLU (conf/norm_batch.yaml; not in the paper), without which the
#   RGB stream dies and the camera goes unused;
# - the end of every expert's steps with BatchNorm in eval mode (conf/norm_eval.yaml: the last 20 %; e5, the finest
#   range, the last 50 %), without which the experts are biased at inference (x +14 cm).
# 42.5k steps, half the paper recipe's (--budget scales them). Measured on the 2-core AMD EPYC with each draw seeded
# by (seed, epoch, frame): ±20° / ±1.5 m on the held-out drive 0.15° / 2.8 cm median-filtered, 0.26° / 4.9 cm
# single-shot, 105 min for the drives, training and the paper's protocol on a shared machine (commit 55f6148,
# bench/results/accuracy.json; with the draws before: 0.13° / 1.8 cm, 81 min for training and the paper's protocol,
# accuracy_draws_before_seeding.json, which records no steps/s; README). On a
# GPU, run the same drives and steps at full size with a copy of this file whose fit_configs leave out
# conf/cpu_small.yaml.
extends: conf/bench_accuracy_paper.yaml
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml]
experts:
  e1: {trainer.max_steps: 15000, model.f: 5.0}
  e2: {trainer.max_steps: 10000, model.f: 10.0}
  e3: {trainer.max_steps: 6000, model.f: 20.0}
  e4: {trainer.max_steps: 6000, model.f: 50.0}
  e5: {trainer.max_steps: 5500, model.f: 100.0, model.norm_eval_fraction: 0.5}
out_dir: runs/bench_accuracy
