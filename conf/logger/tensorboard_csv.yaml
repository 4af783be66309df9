# TensorBoard, and every logged scalar also as <run>/csv/metrics.csv (for a spreadsheet or pandas).
defaults:
  - tensorboard
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  name: csv
  version: ""
