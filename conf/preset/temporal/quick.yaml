# @package _global_
# Keeps the paper's depth (so Table 1's receptive fields hold) at half the width;
# the schedule keeps its shape (constant for 60/110 of the steps, then halving
# every 10/110: here 382 and 64 steps).
model:
  width: 64
data:
  train_sequences: 800
  test_sequences: 160
  val_fraction: 0.05
  batch_size: 16
  num_workers: 1
trainer:
  max_steps: 700
  val_check_interval: 175
  log_every_n_steps: 10
