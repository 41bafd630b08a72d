# With conf/norm_batch.yaml: the last 20 % of every expert's trainer.max_steps run BatchNorm in eval mode
# (model.norm_eval_fraction), so the weights adapt to the running statistics that inference uses. Trained on
# batch statistics alone, the f-halved experts are off at inference by a bias the cascade cannot undo (x +14 cm
# at ±0.5 m on the held-out drive); 1000 more steps in eval mode took it to +1.6 cm (docs/accuracy.md).
model:
  norm_eval_fraction: 0.2
