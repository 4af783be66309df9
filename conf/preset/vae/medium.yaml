# @package _global_
# Longer than quick on more images, for a four-model comparison in about an hour on 2 cores.
model:
  depth: 5
  width: 64
data:
  train_images: 6000
  test_images: 1000
  train_triangulations: 2000
  test_triangulations: 500
  batch_size: 16
  num_workers: 0
task:
  kl_warmup_steps: 600
trainer:
  max_steps: 3000
  val_check_interval: 500
  log_every_n_steps: 10
