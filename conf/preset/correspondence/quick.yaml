# @package _global_
# CPU-sized: six shapes in 8 poses of about 1,000 vertices (5 poses train: 120 pairs; 3 test:
# 36 pairs), half the paper's width at its depth, 2 pairs a batch.
model:
  width: 64
data:
  poses: 8
  test_poses: 3
  vertices: 1000
  source_edge_length: 0.015
  batch_size: 2
  num_workers: 0          # on 2 cores a loader process slows the step
trainer:
  max_steps: 1500
  val_check_interval: 375
  log_every_n_steps: 10
