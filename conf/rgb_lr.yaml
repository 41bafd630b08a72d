# Compose after a training config: the RGB stream trains at a tenth of model.lr, everything else at model.lr
# (model.rgb_lr_scale). For a stream started from ImageNet weights (model.rgb_weights), as fine-tuning a
# pretrained backbone usually is; from scratch it slows the death of the stream's ReLUs, but does not stop it.
# Measured on the 2-core Xeon with the demo's schedule (lr 1e-3, batch 8), `regnet demo --config
# conf/demo_rgb_lr.yaml`, against conf/demo.yaml on the same machine:
#   e1's val/rgb_live_channels at steps 200 / 400 / 800 / 2000: 82 / 73 / 48 / 7 % (without: 7 / 1 / 0 / 0 %);
#   e2 (lr 1e-3, its stream at 1e-4) ends with all of them dead, and so the rest of the cascade;
#   the camera stays unused wherever the channels live (val/camera_ratio_* 1.000 at every validation);
#   test drive 0004, ±20° / ±1.5 m, 100 passes, filtered, per-axis means: 1.23° / 64.6 cm (without: 1.24° /
#   67.7 cm), in 13.2 min.
model:
  rgb_lr_scale: 0.1
