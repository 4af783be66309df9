data:
  _target_: sn.data.correspondence.CorrespondenceDataModule
  shapes:
  - man
  - homer
  - armadillo
  subjects: 10
  poses: 10
  holdout: subjects
  test_subjects: 2
  test_poses: 2
  test_shapes: []
  subject:
    scale_spread: 0.2
    bulges: 8
    bulge_radius: 0.1
    bulge_amplitude: 0.008
  pose:
    handles: 6
    handle_fraction: 0.03
    max_angle: 60.0
    iterations: 30
  augment:
    rotation: none
  test_rotation: none
  up_axis: 'y'
  faust: null
  faust_train: 80
  remeshed: null
  remeshed_train: 80
  vertices: 1000
  remesh: true
  label_tolerance: 0.5
  source_folder: null
  source_edge_length: 0.015
  val_fraction: 0.005
  batch_size: 2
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
  _target_: sn.tasks.correspondence.SiameseCorrespondence
  features: 128
  chunk: 1024
  pictured_pairs: 2
  inputs: hks
  hks:
    eigenpairs: 64
    times: 16
model:
  _target_: sn.nn.SurfaceNetwork
  _partial_: true
  name: learned
  label: learned
  pattern:
  - learned
  - average
  depth: 15
  width: 64
  face_update: replace
  norm: batch
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 0.001
  weight_decay: 1.0e-05
trainer:
  _target_: lightning.pytorch.Trainer
  max_steps: 1500
  accelerator: auto
  devices: 1
  precision: 32-true
  log_every_n_steps: 10
  val_check_interval: 375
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
seed: 1
resume: null
checkpoint_every_n_steps: 500
test_statistics: precise
validation_statistics: precise
threads: 1
