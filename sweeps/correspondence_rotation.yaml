# Do the four models keep their accuracy when every test shape arrives in its own frame? Each is
# trained without and with SO(3) augmentation and tested on shapes rigidly moved by SO(3):
#   python -m sn.run --multirun --config-dir sweeps --config-name correspondence_rotation experiment=quick
# Runs are named model=<name>,data.augment.rotation=<none|so3>.
defaults:
  - config
  - override task: correspondence
  - _self_

data:
  test_rotation: so3

hydra:
  sweeper:
    params:
      model: mlp,pointcloud,laplace,dirac
      data.augment.rotation: none,so3
