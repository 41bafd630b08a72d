# The drives conf/demo_example_720p.yaml generates (conf/synthetic.yaml's split, the rig of
# conf/rigs/example_720p.yaml): the demo trains on synthetic.out only when a fit config says so.
data:
  root: data/synthetic_example_720p
