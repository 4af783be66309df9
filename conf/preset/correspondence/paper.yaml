# @package _global_
# The supplement's setup: 15 blocks of 128 features (the model config), pairs of one shape
# family. It gives no step count or batch size; these are ours: FAUST's 10 subjects in 10 poses
# for each of the six families (the last 2 subjects test: 80 training shapes, 6,320 training
# pairs a family), 4 pairs a batch, 30k steps on the paper's schedule shape.
data:
  subjects: 10
  test_subjects: 2
  poses: 10
trainer:
  max_steps: 30000
  val_check_interval: 1000
