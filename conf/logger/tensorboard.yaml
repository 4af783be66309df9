# The run's loggers, each built through _target_ with save_dir set to the run folder. TensorBoard is
# required: the tasks draw their pictures and meshes into it and sn.report reads it. Its events go
# into the run folder itself, so `tensorboard --logdir outputs` names each run by its folder. Add
# another logger by config alone, e.g. logger=tensorboard_csv, or +logger.name='{_target_: ...}'.
tensorboard:
  _target_: sn.train.RunTensorBoardLogger
  default_hp_metric: false
