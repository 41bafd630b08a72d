# Drives of `make bench-accuracy` (conf/bench_accuracy.yaml and its variants; conf/bench_accuracy_paper.yaml
# generates them): data/synthetic_bench, 12 drives of 40 frames (2011_09_26) and 400 of 4 frames (2011_09_28).
data:
  root: data/synthetic_bench
  train: ["2011_09_26/2011_09_26_drive_000[1-9]_sync", "2011_09_26/2011_09_26_drive_0010_sync",
          "2011_09_28/2011_09_28_drive_*_sync"]
  val: ["2011_09_26/2011_09_26_drive_0011_sync"]
  test: ["2011_09_26/2011_09_26_drive_0012_sync"]
trainer:
  val_check_interval: 2000
