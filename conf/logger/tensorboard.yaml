# The run's loggers, each built through _target_ with save_dir set to the run folder. TensorBoard is
# required: the tasks draw their pictures and meshes into it and sn.report reads it. Add another by
# config alone, e.g. logger=tensorboard_csv, or +logger.name='{_target_: ...}'.
tensorboard:
  _target_: lightning.pytorch.loggers.TensorBoardLogger
  name: tensorboard
  version: ""               # one TensorBoard run per run folder, named by the folder's path
  default_hp_metric: false
