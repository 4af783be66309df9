# Table 1: the four models on the temporal task as one Hydra multirun.
#   python -m sn.run --multirun --config-dir sweeps --config-name temporal_models experiment=quick
# Runs land in outputs/temporal/multirun/<time>/model=<name>/, so TensorBoard names them by model.
defaults:
  - config
  - _self_

hydra:
  sweeper:
    params:
      model: mlp,pointcloud,laplace,dirac
