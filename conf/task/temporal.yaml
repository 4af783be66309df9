name: temporal
metric: smooth L1, mean per sequence
module:
  _target_: sn.tasks.temporal.TemporalPredictor
