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
  simulation: {}
  condition_frames: ${task.condition_frames}
  predict_frames: ${task.predict_frames}
  batch_size: 16
  num_workers: 0
  generation_workers: null
  cache_dir: null
  seed: 0
  verify_cache: true
schedule:
  _target_: sn.tasks.schedules.step_halving
  _partial_: true
  total_steps: ${trainer.max_steps}
  reference_steps: 110000
  constant_steps: 60000
  every: 10000
  factor: 0.5
task:
  _target_: sn.tasks.temporal.TemporalPredictor
  condition_frames: 2
  predict_frames: 40
  pictured_sequences: 2
model:
  _target_: sn.nn.SurfaceNetwork
  _partial_: true
  name: mlp
  depth: 15
  width: 64
  norm: batch
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 0.001
  weight_decay: 1.0e-05
trainer:
  _target_: lightning.pytorch.Trainer
  max_steps: 3000
  accelerator: auto
  devices: 1
  precision: 32-true
  log_every_n_steps: 10
  val_check_interval: 500
  check_val_every_n_epoch: null
  gradient_clip_val: null
  enable_progress_bar: true
callbacks:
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
logger:
  tensorboard:
    _target_: sn.train.RunTensorBoardLogger
    default_hp_metric: false
seed: 0
resume: null
checkpoint_every_n_steps: 500
test_statistics: precise
validation_statistics: precise
threads: null
