# Expert 1 of the paper's cascade: decalibrations up to ±20° and ±1.5 m (Sec. IV-C).
model:
  max_rotation_deg: 20
  max_translation_m: 1.5
# a fit by hand writes here: `regnet experts` writes runs/experts/e1_20deg_1.5m, which the cascade files name
checkpoint:
  dirpath: runs/fit/e1_20deg_1.5m/checkpoints
