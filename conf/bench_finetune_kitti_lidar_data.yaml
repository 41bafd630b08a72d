# conf/bench_accuracy_data.yaml's drives with the 400 short ones scanned by KITTI's HDL-64E layout
# (conf/bench_finetune_kitti_lidar.yaml generates them).
data:
  root: data/synthetic_bench_kittilidar
