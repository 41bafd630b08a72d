# The LiDAR-layout arm (docs/accuracy.md, "The LiDAR's beam layout"): conf/bench_finetune.yaml, its control arm,
# with the 400 short training drives scanned by an HDL-64E-like layout of their own each (`regnet synth --lidar
# random`) instead of the data sheet's. The streets, images, rigs, decalibrations and steps are the control arm's;
# the 10 long training drives and the validation and test drives 0011 / 0012 keep the data sheet's layout.
# Needs runs/bench_accuracy (`make bench-accuracy`). Run:
#   .venv/bin/python bench/bench_accuracy.py --config conf/bench_finetune_lidar.yaml --no-baselines
extends: conf/bench_finetune.yaml
synthetic:
  out: data/synthetic_bench_lidar
  sets:
    - {drives: 12, frames: 40, seed: 7}
    - {drives: 400, frames: 4, seed: 8, date: "2011_09_28", lidar: random}
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml, conf/bench_finetune_fit.yaml,
              conf/bench_finetune_lidar_data.yaml]
out_dir: runs/bench_finetune_lidar
tracking_uri: sqlite:///runs/bench_finetune_lidar/mlflow.db
