# The four models on the MeshMNIST VAE as one Hydra multirun:
#   python -m sn.run --multirun --config-dir sweeps --config-name vae_models experiment=quick
# Runs land in outputs/vae/multirun/<time>/model=<name>/, so TensorBoard names them by model.
defaults:
  - config
  - override task: vae
  - _self_

hydra:
  sweeper:
    params:
      model: mlp,pointcloud,laplace,dirac
