# @package _global_
# Trained until it stops improving (sn.tasks.schedules.plateau): the rate halves after `patience`
# validations without a 1 % lower validation median. Training stops at the first validation after
# which the run has stopped improving by sn.report's own criterion (sn.tasks.stopping: no training
# trend and a validation median within 5 % over the last fifth), or when the rate falls below
# stop_at_lr_floor's threshold (Lightning's EarlyStopping); trainer.max_steps stays a cap.
# Validations come every trainer.val_check_interval steps, so the patience counts those.
# Why not EarlyStopping on the median: with a patience of 6 it stopped Dirac and MLP runs whose
# median still fell by 7.9 % and 25.7 % over their last fifth (docs/results/temporal-diagnosis.md).
schedule:
  _target_: sn.tasks.schedules.plateau
  _partial_: true
  factor: 0.5
  patience: 2
  threshold: 0.01
  min_lr: 0.0
callbacks:
  stop_when_stopped_improving:
    _target_: sn.tasks.stopping.StopWhenStoppedImproving
    min_medians: 5
    min_steps: 0             # a floor under this stop; not trainer.min_steps (sn.tasks.stopping)
  stop_at_lr_floor:
    _target_: lightning.pytorch.callbacks.EarlyStopping
    monitor: schedule/lr
    mode: min
    stopping_threshold: 1.0e-5   # Adam's 1e-3 halved seven times
    patience: 1000000000         # only the floor stops: a constant rate is no reason to
    check_on_train_epoch_end: false
