# @package _global_
# Sec. 6.1: batch 32 for 75 epochs of the 57,000 training images (1,781 steps each), 128
# features, 5 + 5 blocks; the KL weight warms up over 10 epochs, as in the reference code.
model:
  depth: 5
task:
  kl_warmup_steps: 17810
trainer:
  max_steps: 133575
  val_check_interval: 1781
