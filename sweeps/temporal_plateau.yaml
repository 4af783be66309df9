# The four models trained until they stop improving, three training seeds each, on the medium
# data and width: docs/results/temporal-diagnosis.md's cheapest stopping setting. Each run stops at the
# first validation after which sn.report's "Still improving?" calls it stopped (conf/schedule/
# plateau.yaml), or at the 7,000-step cap, up to about 40 min on 2 cores. So seeds are the outer
# loop, and the sweep runs seed by seed over sessions: add seed=1 (or 2) to run one seed's four.
#   python -m sn.run --multirun --config-dir sweeps --config-name temporal_plateau
defaults:
  - config
  - override experiment: medium
  - override schedule: plateau
  - _self_

optimizer:
  lr: 3.0e-3
trainer:
  max_steps: 7000
  val_check_interval: 125

hydra:
  sweeper:
    params:
      seed: 0,1,2
      model: dirac,laplace,pointcloud,mlp
