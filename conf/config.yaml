# The task's config picks its data and schedule; the experiment (paper, quick or smoke)
# picks that task's sizes from conf/preset/<task>/<experiment>.yaml.
defaults:
  - task: temporal
  - model: dirac
  - optimizer: adam
  - trainer: default
  - experiment: paper
  - preset@_global_: ${task}/${experiment}
  - _self_

seed: 0
# Path of a Lightning checkpoint to resume from (e.g. <run>/checkpoints/last.ckpt).
resume: null

hydra:
  run:
    dir: outputs/${hydra:runtime.choices.task}/${model.name}/${now:%Y-%m-%d_%H-%M-%S}-${run_id:}
  sweep:
    dir: outputs/${hydra.runtime.choices.task}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    # Sweep runs are named by their overrides (e.g. model=dirac), not job numbers.
    subdir: ${hydra:job.override_dirname}
  job:
    config:
      override_dirname:
        exclude_keys: [experiment, trainer, hydra.launcher, data.cache_dir]
