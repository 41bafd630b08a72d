# BatchNorm between every convolution and its ReLU (regnet_pl.models.nin; not in the paper). Compose after the
# other configs: regnet fit --config conf/synthetic.yaml --config conf/cpu_small.yaml --config conf/norm_batch.yaml
model:
  norm: batch
