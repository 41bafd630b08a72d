# Expert 5 of the paper's cascade: decalibrations up to ±1° and ±0.1 m (Sec. IV-C).
model:
  max_rotation_deg: 1
  max_translation_m: 0.1
# a fit by hand writes here: `regnet experts` writes runs/experts/e5_1deg_0.1m, which the cascade files name
checkpoint:
  dirpath: runs/fit/e5_1deg_0.1m/checkpoints
