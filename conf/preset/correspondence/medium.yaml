# @package _global_
# The quick data (so one cache serves both: three families in MPI-FAUST's 10 subjects x 10 poses,
# conf/preset/correspondence/quick.yaml) for 4,000 steps.
model:
  width: 64
data:
  shapes: [man, homer, armadillo]
  subjects: 10
  test_subjects: 2
  poses: 10
  vertices: 1000
  source_edge_length: 0.015
  val_fraction: 0.005
  batch_size: 2
  num_workers: 0
trainer:
  max_steps: 4000
  val_check_interval: 500
  log_every_n_steps: 10
