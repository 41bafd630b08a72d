# The matched-layout arm (docs/accuracy.md, "The LiDAR's beam layout"): conf/bench_finetune.yaml, its control arm,
# with the 400 short training drives scanned by the HDL-64E of KITTI's car (`regnet synth --lidar hdl64e-kitti`)
# instead of the data sheet's: what simulating the target sensor's own layout does on the KITTI sample. The
# streets, images, rigs, decalibrations and steps are the control arm's. Needs runs/bench_accuracy. Run:
#   .venv/bin/python bench/bench_accuracy.py --config conf/bench_finetune_kitti_lidar.yaml --no-baselines
extends: conf/bench_finetune.yaml
synthetic:
  out: data/synthetic_bench_kittilidar
  sets:
    - {drives: 12, frames: 40, seed: 7}
    - {drives: 400, frames: 4, seed: 8, date: "2011_09_28", lidar: hdl64e-kitti}
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml, conf/bench_finetune_fit.yaml,
              conf/bench_finetune_kitti_lidar_data.yaml]
out_dir: runs/bench_finetune_kitti_lidar
tracking_uri: sqlite:///runs/bench_finetune_kitti_lidar/mlflow.db
