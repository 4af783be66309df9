# @package _global_
# The supplement's setup: 15 blocks of 128 features (the model config), pairs of one shape
# family. It gives no step count or batch size; these are ours: 20 poses of each of the six
# shapes (18 for training: 1,836 training pairs), 4 pairs a batch, 30k steps on the paper's
# schedule shape.
data:
  poses: 20
  test_poses: 2
trainer:
  max_steps: 30000
  val_check_interval: 1000
