# Photometric jitter of every training image (regnet_pl.data.photometric): contrast ×[1/2.5, 2.5], brightness
# ±0.15, gamma ×[1/1.5, 1.5], saturation ×[1/2, 2], white balance ±10 %, blur and noise, drawn per sample, so
# what the RGB stream learns survives another camera's (or the real world's) look. Compose after a data config:
#   regnet fit --config conf/synthetic.yaml --config conf/cpu_small.yaml --config conf/photometric.yaml
data:
  photometric: 1.0
