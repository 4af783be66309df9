# @package _global_
# Trained until it stops improving (sn.tasks.schedules.plateau): the rate halves after `patience`
# validations without a 1 % lower validation median, and training stops when the median has not
# improved for stop_on_plateau.patience validations or the rate falls below stop_at_lr_floor's
# threshold; trainer.max_steps stays a cap. Validations come every trainer.val_check_interval steps,
# so the patiences count those. Lightning's own EarlyStopping does both stops.
schedule:
  _target_: sn.tasks.schedules.plateau
  _partial_: true
  factor: 0.5
  patience: 2
  threshold: 0.01
  min_lr: 0.0
callbacks:
  stop_on_plateau:
    _target_: lightning.pytorch.callbacks.EarlyStopping
    monitor: loss/validation_median
    mode: min
    patience: 6
    check_on_train_epoch_end: false
  stop_at_lr_floor:
    _target_: lightning.pytorch.callbacks.EarlyStopping
    monitor: schedule/lr
    mode: min
    stopping_threshold: 1.0e-5   # Adam's 1e-3 halved seven times
    patience: 1000000000         # only the floor stops: a constant rate is no reason to
    check_on_train_epoch_end: false
