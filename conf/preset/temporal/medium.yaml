# @package _global_
# Table 1's order at CPU scale (docs/results/temporal-diagnosis.md). The quick data (so one cache
# serves both), width and depth, and 3,000 steps instead of 700: the models separate only
# after they learn the landing, which takes thousands of steps (at width 32 Dirac reached
# only 83.9 by then). The schedule keeps its shape (halving from step 1,636).
model:
  width: 64
data:
  train_sequences: 800
  test_sequences: 160
  val_fraction: 0.05
  batch_size: 16
  num_workers: 0          # on 2 cores a loader process slows the step (0.45 s vs 0.33 s)
trainer:
  max_steps: 3000
  val_check_interval: 500
  log_every_n_steps: 10
