# Lightning callbacks of every run, each built through _target_; add one by config alone, e.g.
#   +callbacks.stop='{_target_: lightning.pytorch.callbacks.EarlyStopping, monitor: loss/validation}'
# The run's own checkpointing (sn.train.RunCheckpoints) is not here: resuming and sn.predict rely
# on its checkpoints/last.ckpt.
learning_rate:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
# Precise BatchNorm (sn.tasks.statistics): the running statistics recomputed with the current
# weights as the plain average over this many training batches, at the end of training (before
# the final checkpoint and the test) and before each validation (put back after it). 0 keeps the
# running statistics of training, the paper's protocol: final_batches=0 validation_batches=0.
# The defaults are measured in docs/results/precise-batchnorm.md.
precise_batchnorm:
  _target_: sn.tasks.statistics.PreciseBatchNorm
  final_batches: 100
  validation_batches: 10
  seed: ${seed}
