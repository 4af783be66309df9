# @package _global_
# The paper's scale (the default): the task's preset conf/preset/<task>/paper.yaml
# sets its length, e.g. 110k steps for the temporal task.
# This group holds no keys: Hydra interpolates only a config group's choice into the defaults list
# (config.yaml's `preset@_global_: ${task}/${experiment}`), so the experiment's name is a group.
