# conf/bench_accuracy_data.yaml's drives with the 400 short ones scanned by random LiDAR layouts
# (conf/bench_finetune_lidar.yaml generates them).
data:
  root: data/synthetic_bench_lidar
