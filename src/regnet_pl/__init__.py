"""regnet-pl: RegNet LiDAR-camera extrinsic calibration in PyTorch Lightning."""
__version__ = "0.1.0"
