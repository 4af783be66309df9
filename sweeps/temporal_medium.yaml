# Table 1's finding on a CPU: the four models, three training seeds each, on one fixed dataset.
#   python -m sn.run --multirun --config-dir sweeps --config-name temporal_medium
# Runs land in outputs/temporal/multirun/<time>/model=<name>,seed=<s>/.
defaults:
  - temporal_models
  - override experiment: medium
  - _self_

hydra:
  sweeper:
    params:
      model: dirac,laplace,pointcloud,mlp
      seed: 0,1,2
