# @package _global_
data:
  shapes: [man, homer, camel]
  subjects: 2
  test_subjects: 1
  poses: 2
  vertices: 200
  source_edge_length: 0.03
  val_fraction: 0.2
  batch_size: 2
trainer:
  max_steps: 4
  val_check_interval: 4
  limit_val_batches: 1
  log_every_n_steps: 1
  enable_model_summary: false
callbacks:
  precise_batchnorm:      # few batches: the tests' runs stay quick
    final_batches: 3
    validation_batches: 2
