# Tests and smoke runs: 2 drives x 3 frames (seconds to generate).
drives: 2
frames: 3
seed: 0
