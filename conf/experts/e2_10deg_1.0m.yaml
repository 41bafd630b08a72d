# Expert 2 of the paper's cascade: decalibrations up to ±10° and ±1.0 m (Sec. IV-C).
model:
  max_rotation_deg: 10
  max_translation_m: 1.0
# a fit by hand writes here: `regnet experts` writes runs/experts/e2_10deg_1.0m, which the cascade files name
checkpoint:
  dirpath: runs/fit/e2_10deg_1.0m/checkpoints
