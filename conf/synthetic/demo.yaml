# `make demo`: the drives conf/synthetic.yaml trains on (2011_09_26 drives 0001-0004, 40 frames each).
drives: 4
frames: 40
seed: 0
