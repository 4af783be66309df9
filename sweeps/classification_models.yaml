# The four models on shape classification as one Hydra multirun:
#   python -m sn.run --multirun --config-dir sweeps --config-name classification_models experiment=quick
# Runs land in outputs/classification/multirun/<time>/model=<name>/.
defaults:
  - config
  - override task: classification
  - _self_

hydra:
  sweeper:
    params:
      model: mlp,pointcloud,laplace,dirac
