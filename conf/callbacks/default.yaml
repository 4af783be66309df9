# Lightning callbacks of every run, each built through _target_; add one by config alone, e.g.
#   +callbacks.stop='{_target_: lightning.pytorch.callbacks.EarlyStopping, monitor: loss/validation}'
# The run's own checkpointing (sn.train.RunCheckpoints) is not here: resuming and sn.predict rely
# on its checkpoints/last.ckpt.
learning_rate:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
# Precise BatchNorm (sn.tasks.statistics): where test_statistics (validation_statistics) is
# precise, the running statistics recomputed with the current weights as the plain average over
# this many training batches, at the end of training (before the final checkpoint and the test)
# and before each validation (put back after it); batch and running need no batches. Neither
# precise nor running is the authors' protocol: their code tests with each batch's own statistics,
# test_statistics=batch. The counts are measured in docs/results/precise-batchnorm.md.
precise_batchnorm:
  _target_: sn.tasks.statistics.PreciseBatchNorm
  final_batches: 100
  validation_batches: 10
  seed: ${seed}
  test: ${test_statistics}
  validation: ${validation_statistics}
