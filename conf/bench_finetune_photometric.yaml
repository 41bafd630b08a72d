# The photometric-jitter arm (docs/accuracy.md, "Photometric jitter"): conf/bench_finetune.yaml with every training
# image jittered at strength 1 (data.photometric, regnet_pl.data.photometric). Run:
#   .venv/bin/python bench/bench_accuracy.py --config conf/bench_finetune_photometric.yaml --no-baselines
extends: conf/bench_finetune.yaml
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml, conf/bench_finetune_fit.yaml, conf/photometric.yaml]
out_dir: runs/bench_finetune_photometric
tracking_uri: sqlite:///runs/bench_finetune_photometric/mlflow.db
