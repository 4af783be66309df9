# @package _global_
# CPU-sized: six shape families, 5 subjects each in 3 poses of about 1,000 vertices; the last 2
# subjects of every family are test (9 training shapes a family: 432 training pairs; 6 test
# shapes a family: 180 test pairs, within and across the test subjects); half the paper's width at
# its depth, 2 pairs a batch.
model:
  width: 64
data:
  subjects: 5
  test_subjects: 2
  poses: 3
  test_poses: 1
  vertices: 1000
  source_edge_length: 0.015
  batch_size: 2
  num_workers: 0          # on 2 cores a loader process slows the step
trainer:
  max_steps: 1500
  val_check_interval: 375
  log_every_n_steps: 10
