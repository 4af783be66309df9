# The Table 1 sweep on a SLURM cluster through Hydra's submitit launcher, one GPU per model:
#   python -m sn.run --multirun --config-dir sweeps --config-name temporal_models_slurm
# Set the partition and limits for your cluster on the command line, e.g.
#   hydra.launcher.partition=gpu hydra.launcher.timeout_min=2880
defaults:
  - temporal_models
  - override hydra/launcher: submitit_slurm
  - _self_

trainer:
  accelerator: gpu
  devices: 1

hydra:
  launcher:
    gpus_per_node: 1
    tasks_per_node: 1
    cpus_per_task: 8
    mem_gb: 32
    timeout_min: 2880
