# Fit overrides of the fine-tuning benches (conf/bench_finetune*.yaml): validate every 500 steps, so that each
# expert's last validation falls in its BatchNorm eval-mode end (conf/norm_eval.yaml) and every expert has one.
trainer:
  val_check_interval: 500
