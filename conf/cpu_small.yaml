# CPU-scale variant: a quarter-size input and a quarter of the channels, larger batches and learning rate
# so a useful expert trains in minutes on 2 cores. Compose after a data config:
#   regnet fit --config conf/synthetic.yaml --config conf/cpu_small.yaml
model:
  width: 0.25
  depth_width: 0.5
  lr: 3.0e-4
data:
  scale: 0.25
  densify_kernel: 3
  batch_size: 8
  cache_frames: true
trainer:
  precision: 32
