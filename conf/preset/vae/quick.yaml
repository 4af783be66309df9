# @package _global_
# CPU-sized: the first 2,000 / 400 images, half the paper's width, batch 16.
model:
  depth: 5
  width: 64
data:
  train_images: 2000
  test_images: 400
  train_triangulations: 1000
  test_triangulations: 200
  batch_size: 16
  num_workers: 0          # on 2 cores a loader process slows the step
task:
  kl_warmup_steps: 300
trainer:
  max_steps: 1500
  val_check_interval: 375
  log_every_n_steps: 10
