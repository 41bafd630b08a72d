# `regnet demo --config conf/demo_bn.yaml`: the demo with `make bench-accuracy`'s recipe (f = 100 / max_rotation_deg,
# BatchNorm, the last 20 % of every expert's steps in BatchNorm eval mode, e5 50 %; conf/bench_accuracy.yaml).
# Measured before K followed the rounded resize, on the 2-core AMD EPYC beside the plain demo (both at once,
# 12-14 min each; test drive 0004, ±20° / ±1.5 m, 100 passes, filtered, means per axis): the RGB stream stays
# alive in every stage (dead in all five with conf/demo.yaml), translation 63 → 40 cm (z 43 → 8.7 cm), rotation 1.19° → 1.70° (yaw 2.5° → 3.7°). At the
# demo's 5300 steps it trades rotation for translation, so `make demo` keeps conf/demo.yaml.
extends: conf/demo.yaml
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/norm_batch.yaml, conf/norm_eval.yaml]
experts:
  e1: {model.f: 5.0}
  e2: {model.f: 10.0}
  e3: {model.f: 20.0}
  e4: {model.f: 50.0}
  e5: {model.f: 100.0, model.norm_eval_fraction: 0.5}
out_dir: runs/demo_bn
