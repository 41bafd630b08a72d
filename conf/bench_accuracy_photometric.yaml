# `make bench-accuracy` (conf/bench_accuracy.yaml) with every training image photometrically jittered at strength 1
# (conf/photometric.yaml, data.photometric; docs/accuracy.md, "Photometric jitter"). The jitter has its own random
# stream, so the decalibrations, the initialisation and the sample order are those of the reference run: the two
# runs differ in the camera images alone. Run:
#   make bench-accuracy BENCH_ACCURACY_ARGS="--config conf/bench_accuracy_photometric.yaml --no-baselines"
extends: conf/bench_accuracy.yaml
fit_configs: [conf/synthetic.yaml, conf/cpu_small.yaml, conf/demo_fit.yaml, conf/bench_accuracy_data.yaml,
              conf/norm_batch.yaml, conf/norm_eval.yaml, conf/photometric.yaml]
out_dir: runs/bench_accuracy_photometric
tracking_uri: sqlite:///runs/bench_accuracy_photometric/mlflow.db
