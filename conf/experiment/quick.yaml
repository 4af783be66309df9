# @package _global_
# CPU-sized (`make demo`): ≤ 15 min on 2 cores, data generation included.
# Its sizes are the task's own: conf/preset/<task>/quick.yaml.
# This group holds no keys: Hydra interpolates only a config group's choice into the defaults list
# (config.yaml's `preset@_global_: ${task}/${experiment}`), so the experiment's name is a group.
