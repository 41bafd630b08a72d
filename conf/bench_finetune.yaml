# Control arm of the photometric-jitter experiment (docs/accuracy.md, "Photometric jitter"): the five experts of
# `make bench-accuracy` (runs/bench_accuracy, conf/bench_accuracy.yaml) fine-tuned for a fifth of their steps more,
# each from its own best checkpoint, on the same drives, decalibrations and schedule, without jitter. Its partner,
# conf/bench_finetune_photometric.yaml, differs only in data.photometric, so the two tell what the jitter does and
# not what more steps do. Needs runs/bench_accuracy (`make bench-accuracy`). Run:
#   .venv/bin/python bench/bench_accuracy.py --config conf/bench_finetune.yaml --no-baselines
extends: conf/bench_accuracy.yaml
warm_start: false
# every expert starts from its own best checkpoint of the reference run
fine_tune_from: runs/bench_accuracy/experts
# validation (and so best.ckpt) every 500 steps: the base file's 2000 would leave e1's last 1000 steps, with
# BatchNorm in eval mode, out of its best checkpoint and e3-e5 without any validation
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml, conf/bench_finetune_fit.yaml]
experts:
  e1: {trainer.max_steps: 3000}
  e2: {trainer.max_steps: 2000}
  e3: {trainer.max_steps: 1200}
  e4: {trainer.max_steps: 1200}
  e5: {trainer.max_steps: 1100}
out_dir: runs/bench_finetune
tracking_uri: sqlite:///runs/bench_finetune/mlflow.db
