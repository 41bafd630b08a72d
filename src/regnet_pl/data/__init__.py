"""Frame sources (KITTI raw, KITTI odometry, own rig, synthetic), decalibration sampling, DataModule."""
