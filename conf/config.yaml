# Paper-scale defaults (Sec. 6.2). `experiment=quick` / `experiment=smoke` shrink them.
defaults:
  - task: temporal
  - data: ${task}
  - model: dirac
  - optimizer: adam
  - schedule: paper
  - trainer: default
  - experiment: null
  - _self_

seed: 0
# Path of a Lightning checkpoint to resume from (e.g. <run>/checkpoints/last.ckpt).
resume: null

hydra:
  run:
    dir: outputs/${task.name}/${model.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/${task.name}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    # Sweep runs are named by their overrides (e.g. model=dirac), not job numbers.
    subdir: ${hydra:job.override_dirname}
  job:
    config:
      override_dirname:
        exclude_keys: [experiment, trainer, hydra.launcher, data.cache_dir]
