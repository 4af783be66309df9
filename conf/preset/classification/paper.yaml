# @package _global_
# GPU-sized: 12 classes x 10 subjects x 10 poses of about 2,000 vertices (the last 2 subjects of
# every class test: 960 training shapes, 240 test), 15 blocks of 128 features, 8 shapes a batch.
# The paper has no classification experiment: these sizes are ours.
trainer:
  max_steps: 30000
  val_check_interval: 1000
