# @package _global_
# Temporal prediction of falling patches (Sec. 6.2, Table 1): 2 frames in, 40 out.
defaults:
  - /data: temporal
  - /schedule: paper
  - _self_

task:
  _target_: sn.tasks.temporal.TemporalPredictor
  condition_frames: 2
  predict_frames: 40
  pictured_sequences: 2   # test sequences shown in TensorBoard at each validation (0: none)
