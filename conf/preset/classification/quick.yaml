# @package _global_
# CPU-sized: 12 classes x 4 subjects x 2 poses of about 800 vertices; the last subject of every
# class is test (72 training shapes, 24 test); half the paper's width at its depth.
model:
  width: 64
data:
  subjects: 4
  test_subjects: 1
  poses: 2
  vertices: 800
  source_edge_length: 0.015
trainer:
  max_steps: 1000
  val_check_interval: 250
  log_every_n_steps: 10
