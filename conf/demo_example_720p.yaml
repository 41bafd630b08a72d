# `regnet demo --config conf/demo_example_720p.yaml`: the demo on drives seen by another rig than KITTI's, the one
# in conf/rigs/example_720p.yaml (regnet synth --rig FILE; docs/own_rig.md, "Synthetic drives with your camera and
# LiDAR"), with the demo's crop and schedule. Against `make demo`'s cascade (KITTI's rig) on this rig's test drive,
# it tells what training on one's own rig is worth. Measured (2-core Xeon, 15.3 min; test drive 0004, ±20° / ±1.5 m,
# 100 passes, median-filtered means of the per-axis errors): 1.86° / 49.0 cm on this rig's drive, against 8.46° /
# 81.3 cm for make demo's cascade on it; on KITTI's rig 10.78° / 69.4 cm, against 1.24° / 67.7 cm (docs/own_rig.md).
extends: conf/demo.yaml
synthetic:
  out: data/synthetic_example_720p
  rig: conf/rigs/example_720p.yaml
fit_configs: [conf/synthetic.yaml, conf/demo_example_720p_data.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml]
out_dir: runs/demo_example_720p
experiment: regnet-demo-example-720p
