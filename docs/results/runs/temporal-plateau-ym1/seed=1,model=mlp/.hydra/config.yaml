data:
  _target_: sn.data.temporal.TemporalDataModule
  train_sources:
  - man
  - armadillo
  - camel
  - bear
  - bunny00
  - refined_elephant
  - triceratops
  test_sources:
  - homer
  - bull
  - dino
  source_folder: null
  source_edge_length: 0.01
  train_sequences: 800
  test_sequences: 160
  val_fraction: 0.05
  window_offsets: 1
  patch: {}
  simulation:
    ym: 1.0
  condition_frames: ${task.condition_frames}
  predict_frames: ${task.predict_frames}
  batch_size: 16
  num_workers: 0
  generation_workers: null
  cache_dir: null
  seed: 0
  verify_cache: true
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
    min_steps: 4000
  stop_at_lr_floor:
    _target_: lightning.pytorch.callbacks.EarlyStopping
    monitor: schedule/lr
    mode: min
    stopping_threshold: 1.0e-05
    patience: 1000000000
    check_on_train_epoch_end: false
  learning_rate:
    _target_: lightning.pytorch.callbacks.LearningRateMonitor
    logging_interval: step
  precise_batchnorm:
    _target_: sn.tasks.statistics.PreciseBatchNorm
    final_batches: 100
    validation_batches: 10
    seed: ${seed}
    test: ${test_statistics}
    validation: ${validation_statistics}
task:
  _target_: sn.tasks.temporal.TemporalPredictor
  condition_frames: 2
  predict_frames: 40
  pictured_sequences: 2
model:
  _target_: sn.nn.SurfaceNetwork
  _partial_: true
  name: mlp
  label: MLP
  pattern:
  - identity
  depth: 15
  width: 64
  norm: batch
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 0.003
  weight_decay: 1.0e-05
trainer:
  _target_: lightning.pytorch.Trainer
  max_steps: 6500
  accelerator: auto
  devices: 1
  precision: 32-true
  log_every_n_steps: 10
  val_check_interval: 125
  check_val_every_n_epoch: null
  gradient_clip_val: null
  enable_progress_bar: true
logger:
  tensorboard:
    _target_: sn.train.RunTensorBoardLogger
    default_hp_metric: false
seed: 1
resume: null
checkpoint_every_n_steps: 500
test_statistics: precise
validation_statistics: precise
threads: 1
