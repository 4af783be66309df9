# @package _global_
# CPU-sized, long enough for the models to separate: a four-model, two-seed sweep
# in ≤ 2 h on 2 cores. Its sizes are the task's own: conf/preset/<task>/medium.yaml.
# This group holds no keys: Hydra interpolates only a config group's choice into the defaults list
# (config.yaml's `preset@_global_: ${task}/${experiment}`), so the experiment's name is a group.
