# The five models (Table 1's four and the learned operator) trained until they stop improving, three
# training seeds each, on the medium data and width: docs/results/temporal-diagnosis.md's cheapest
# stopping setting. Each run stops at the
# first validation after which sn.report's "Still improving?" calls it stopped (conf/schedule/
# plateau.yaml), but not before step 4,000, or at the 6,500-step cap: Dirac's 0.36 s a step makes that
# about 39 min on 2 cores, the learned operator's up to 1.8x that. So seeds are the outer loop, and
# the sweep runs seed by seed over sessions: add seed=1 (or 2) to run one seed's five.
# Why the 4,000-step floor: without it Laplace seed 2 stopped at 2,250 steps on a plateau in mid-descent
# (its last fifth, 450 steps, was too short to see through), and past it its validation median fell
# from 59.7 to 28.1 by step 4,000 (docs/results/temporal-diagnosis.md).
#   python -m sn.run --multirun --config-dir sweeps --config-name temporal_plateau
defaults:
  - config
  - override experiment: medium
  - override schedule: plateau
  - _self_

optimizer:
  lr: 3.0e-3
trainer:
  max_steps: 6500
  val_check_interval: 125
callbacks:
  stop_when_stopped_improving:
    min_steps: 4000

hydra:
  sweeper:
    params:
      seed: 0,1,2
      model: dirac,laplace,pointcloud,mlp,learned
