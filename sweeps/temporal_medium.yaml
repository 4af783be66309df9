# Table 1's finding on a CPU: the four models, three training seeds each, on one fixed dataset.
#   python -m sn.run --multirun --config-dir sweeps --config-name temporal_medium
# Runs land in outputs/temporal/multirun/<time>/seed=<s>,model=<name>/. Seeds are the outer loop,
# so a sweep cut short still holds whole seeds of all four models.
defaults:
  - config
  - override experiment: medium
  - _self_

hydra:
  sweeper:
    params:
      seed: 0,1,2
      model: dirac,laplace,pointcloud,mlp
