# conf/bench_finetune_traffic_data.yaml for the fixed generator's heavy traffic (conf/bench_finetune_traffic_seed1.yaml
# generates it).
data:
  root: data/synthetic_bench_traffic_seed1
