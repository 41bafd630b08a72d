# `regnet demo --config conf/demo_rgb_lr.yaml`: the demo with the RGB stream at a tenth of the learning rate
# (conf/rgb_lr.yaml, where the measured result is). At this budget the camera goes unused either way.
extends: conf/demo.yaml
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/rgb_lr.yaml]
out_dir: runs/demo_rgb_lr
