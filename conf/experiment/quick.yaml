# @package _global_
# CPU-sized preset (`make demo`): ≤ 15 min on 2 cores, data generation included.
# Keeps the paper's depth (so Table 1's receptive fields hold) at half the width,
# and the paper's schedule shape (constant for 60/110 of the steps, then halving
# every 10/110).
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
schedule:
  constant_steps: 382
  every: 64
