# The paper's offline cascade (Sec. IV-C): five experts, largest range first, each re-projecting the LiDAR
# points with the estimate of the one before. Checkpoint paths are relative to this file's folder; they exist
# after `make experts` (`regnet experts`), which also writes runs/experts/offline.yaml.
# Entries may also be MLflow URIs (runs:/<run_id>/<path>, models:/<name>/<version>), resolved at tracking_uri.
name: offline
representation: dual_quaternion
experts:
  - ../../runs/experts/e1_20deg_1.5m/checkpoints/best.ckpt
  - ../../runs/experts/e2_10deg_1.0m/checkpoints/best.ckpt
  - ../../runs/experts/e3_5deg_0.5m/checkpoints/best.ckpt
  - ../../runs/experts/e4_2deg_0.2m/checkpoints/best.ckpt
  - ../../runs/experts/e5_1deg_0.1m/checkpoints/best.ckpt
