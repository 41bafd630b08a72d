# The heavy-traffic arm (docs/accuracy.md, "The LiDAR's beam layout"): conf/bench_finetune_lidar.yaml with the 400
# short training drives in heavy traffic as well (`regnet synth --traffic heavy`: a third of the vehicles lorries
# and buses, parked lorries too, always one close ahead), so that the rings often meet tall sides close by, as
# beside the truck in the KITTI sample. Decalibrations and steps are the other arms'; the streets differ where the
# traffic does. The results in docs/accuracy.md come from the heavy traffic of commit 2c50343, before lorries
# were kept from overlapping; this file now writes the fixed one into an empty data folder (drives already written there
# are kept; conf/bench_finetune_traffic_seed1.yaml uses a folder of its own). Needs runs/bench_accuracy. Run:
#   .venv/bin/python bench/bench_accuracy.py --config conf/bench_finetune_traffic.yaml --no-baselines
extends: conf/bench_finetune_lidar.yaml
synthetic:
  out: data/synthetic_bench_traffic
  sets:
    - {drives: 12, frames: 40, seed: 7}
    - {drives: 400, frames: 4, seed: 8, date: "2011_09_28", lidar: random, traffic: heavy}
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml, conf/bench_finetune_fit.yaml,
              conf/bench_finetune_traffic_data.yaml]
out_dir: runs/bench_finetune_traffic
tracking_uri: sqlite:///runs/bench_finetune_traffic/mlflow.db
