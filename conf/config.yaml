# The task's config picks its data and schedule; the experiment (paper, quick or smoke)
# picks that task's sizes from conf/preset/<task>/<experiment>.yaml.
defaults:
  - task: temporal
  - model: dirac
  - optimizer: adam
  - trainer: default
  - callbacks: default
  - logger: tensorboard
  - experiment: paper
  - preset@_global_: ${task}/${experiment}
  - _self_

seed: 0
# A run folder to continue in place from its checkpoints/last.ckpt (e.g. outputs/temporal/dirac/<time>),
# or a checkpoint file to start a new run from.
resume: null
# checkpoints/last.ckpt is written every this many steps, at the end, and on SIGTERM.
checkpoint_every_n_steps: 500
# What BatchNorm normalises the test and each validation by (sn.tasks.statistics): precise, the
# running statistics recomputed with the final weights over callbacks.precise_batchnorm's training
# batches (sn's default: the test is the trained network's, not BatchNorm's lag); running, the
# running statistics of training (PyTorch's evaluation mode); batch, each batch normalised by its
# own statistics, as the authors' code tests Table 1 (model.eval() is never called there), so the
# number depends on data.batch_size and the test set's order, which results.json records.
test_statistics: precise
validation_statistics: precise
# torch's CPU threads for this run (null: torch's default, one per core). Running k jobs on one
# machine, give each cores / k: more threads than cores make every job many times slower
# (docs/results/performance.md).
threads: null

hydra:
  callbacks:
    # A sweep in which a run failed on a user error exits 1 at its end, naming the runs.
    sweep_failures:
      _target_: sn.run.SweepFailures
  # A resume in place writes its config into .hydra/resume-<n>/, never over the run's own.
  output_subdir: ${resume_subdir:${resume}}
  run:
    # Config values are made safe as folder names (model.name=../x stays inside outputs/).
    dir: ${run_dir:${resume},outputs/${hydra:runtime.choices.task}/${path_part:${model.name}}/${now:%Y-%m-%d_%H-%M-%S}-${run_id:}}
  sweep:
    dir: outputs/${hydra.runtime.choices.task}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    # Sweep runs are named by what the sweep varies (e.g. model=dirac), not job numbers.
    subdir: ${sweep_run_name:${hydra:overrides.task},${hydra:sweeper.params},${hydra:sweep.dir}}
