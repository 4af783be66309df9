# The four models on dense correspondence as one Hydra multirun:
#   python -m sn.run --multirun --config-dir sweeps --config-name correspondence_models experiment=quick
# Runs land in outputs/correspondence/multirun/<time>/model=<name>/, so TensorBoard names them by model.
defaults:
  - config
  - override task: correspondence
  - _self_

hydra:
  sweeper:
    params:
      model: mlp,pointcloud,laplace,dirac
