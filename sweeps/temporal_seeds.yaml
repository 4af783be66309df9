# Table 1's four models with three training seeds each, at half temporal_medium's steps: on the
# 2-core CPU of docs/results/temporal-diagnosis.md a seed of the four took 54 min (the twelve runs about
# 2.7 h, against an estimated 3.6 h for temporal_medium's):
#   python -m sn.run --multirun --config-dir sweeps --config-name temporal_seeds
#   python -m sn.report outputs/temporal/multirun/<time>
# The medium data, width and depth, trained for 1,500 steps instead of 3,000. The paper
# schedule scales with the steps: constant to step 818, then halved every 136 steps, six times by
# the end as the steps round (the 3,000-step preset: five).
# Seeds are the outer loop, so a sweep cut short still holds whole seeds of all four models.
defaults:
  - config
  - override experiment: medium
  - _self_

trainer:
  max_steps: 1500
  val_check_interval: 250

hydra:
  sweeper:
    params:
      seed: 0,1,2
      model: dirac,laplace,pointcloud,mlp
