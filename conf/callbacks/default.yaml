# Lightning callbacks of every run, each built through _target_; add one by config alone, e.g.
#   +callbacks.stop='{_target_: lightning.pytorch.callbacks.EarlyStopping, monitor: val/loss}'
# The run's own checkpointing (sn.train.RunCheckpoints) is not here: resuming and sn.predict rely
# on its checkpoints/last.ckpt.
learning_rate:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
