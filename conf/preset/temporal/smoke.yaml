# @package _global_
data:
  train_sequences: 40
  test_sequences: 8
  val_fraction: 0.2
  batch_size: 4
  num_workers: 0
  simulation:
    frames: 42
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
