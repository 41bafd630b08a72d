# conf/bench_accuracy_data.yaml's drives with the 400 short ones in heavy traffic, scanned by random LiDAR layouts
# (conf/bench_finetune_traffic.yaml generates them).
data:
  root: data/synthetic_bench_traffic
