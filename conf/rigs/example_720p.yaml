# An example rig that is not KITTI's, for `regnet synth --rig conf/rigs/example_720p.yaml` (conf/demo_example_720p.yaml):
# a 1280×720 camera with f = 1000 px (63° wide, against KITTI's 81°), turned 12° to the left of the LiDAR's x and
# about 10 cm below it. Written by regnet_pl.data.rig.write_rig_calib, the format of an own rig's calib.yaml.
# regnet-pl own-rig calibration (docs/own_rig.md)
# K: camera intrinsics, pixels. T_cam_velo: LiDAR -> camera, metres. image_size: [height, width].
K:
  - [1000.0, 0.0, 639.5]
  - [0.0, 1000.0, 359.5]
  - [0.0, 0.0, 1.0]
T_cam_velo:
  - [0.20791169081775934, -0.9781476007338057, 0.0, 0.2]
  - [0.0, 0.0, -1.0, -0.1]
  - [0.9781476007338057, 0.20791169081775934, 0.0, -0.3]
  - [0.0, 0.0, 0.0, 1.0]
image_size: [720, 1280]
