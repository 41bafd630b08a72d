# Expert 3 of the paper's cascade: decalibrations up to ±5° and ±0.5 m (Sec. IV-C).
model:
  max_rotation_deg: 5
  max_translation_m: 0.5
# a fit by hand writes here: `regnet experts` writes runs/experts/e3_5deg_0.5m, which the cascade files name
checkpoint:
  dirpath: runs/fit/e3_5deg_0.5m/checkpoints
