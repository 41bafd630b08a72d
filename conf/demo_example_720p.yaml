# `regnet demo --config conf/demo_example_720p.yaml`: the demo on drives seen by another rig than KITTI's, the one
# in conf/rigs/example_720p.yaml (regnet synth --rig FILE; docs/own_rig.md, "Synthetic drives with your camera and
# LiDAR"), with the demo's crop and schedule. Against `make demo`'s cascade (KITTI's rig) on this rig's test drive,
# it tells what training on one's own rig is worth.
extends: conf/demo.yaml
synthetic:
  out: data/synthetic_example_720p
  rig: conf/rigs/example_720p.yaml
fit_configs: [conf/synthetic.yaml, conf/demo_example_720p_data.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml]
out_dir: runs/demo_example_720p
experiment: regnet-demo-example-720p
