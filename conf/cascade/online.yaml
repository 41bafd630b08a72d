# The paper's online cascade (Sec. IV-C, Fig. 8): for small decalibrations (up to 2° / 0.2 m), only the two
# smallest experts. Checkpoints as written by `make experts` (`regnet experts`), relative to this file's folder.
name: online
representation: dual_quaternion
experts:
  - ../../runs/experts/e4_2deg_0.2m/checkpoints/best.ckpt
  - ../../runs/experts/e5_1deg_0.1m/checkpoints/best.ckpt
