# @package _global_
# Sec. 6.2: 110k steps of 32 sequences (the data config's defaults are the paper's).
trainer:
  max_steps: 110000
  val_check_interval: 2000
