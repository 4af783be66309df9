# Shapes in any orientation: the five models on heat kernel signature inputs (intrinsic), three
# training seeds each (the outer loop, so that an interrupted sweep leaves whole seeds), tested as
# trained and then on test shapes each moved by its own SO(3) rotation:
#   python -m sn.run --multirun --config-dir sweeps --config-name correspondence_hks seed=0
#   python -m sn.evaluate --sweep <its folder> data.test_rotation=so3
# Add data.augment.rotation=so3 for the models that are not rotation-invariant by construction
# (Dirac, learned: tests/test_rotation_invariance.py). Runs are named seed=<s>,model=<name>.
defaults:
  - config
  - override task: correspondence
  - override experiment: quick
  - _self_

task:
  inputs: hks

hydra:
  sweeper:
    params:
      seed: 0,1,2
      model: dirac,laplace,pointcloud,mlp,learned
