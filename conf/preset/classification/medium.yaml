# @package _global_
# Longer than quick, with more subjects and poses, for a four-model comparison on 2 cores.
model:
  width: 64
data:
  subjects: 6
  test_subjects: 2
  poses: 4
  vertices: 1000
  source_edge_length: 0.015
trainer:
  max_steps: 3000
  val_check_interval: 500
  log_every_n_steps: 10
