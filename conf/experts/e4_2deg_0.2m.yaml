# Expert 4 of the paper's cascade: decalibrations up to ±2° and ±0.2 m (Sec. IV-C).
model:
  max_rotation_deg: 2
  max_translation_m: 0.2
# a fit by hand writes here: `regnet experts` writes runs/experts/e4_2deg_0.2m, which the cascade files name
checkpoint:
  dirpath: runs/fit/e4_2deg_0.2m/checkpoints
