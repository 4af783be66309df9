# The four models on the FAUST-layout correspondence benchmark (experiment=quick: three families,
# 10 subjects x 10 poses each), three training seeds each, on one fixed dataset:
#   python -m sn.run --multirun --config-dir sweeps --config-name correspondence_seeds
# Runs land in outputs/correspondence/multirun/<time>/seed=<s>,model=<name>/. Seeds are the outer
# loop, so a sweep cut short (about 6-8 min a run on 2 cores) still holds whole seeds of all four.
defaults:
  - config
  - override task: correspondence
  - override experiment: quick
  - _self_

hydra:
  sweeper:
    params:
      seed: 0,1,2
      model: dirac,laplace,pointcloud,mlp
