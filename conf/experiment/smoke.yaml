# @package _global_
# Tiny preset for tests: shrinks data and steps, keeps the configured depth and width.
# Its sizes are the task's own: conf/preset/<task>/smoke.yaml.
# This group holds no keys: Hydra interpolates only a config group's choice into the defaults list
# (config.yaml's `preset@_global_: ${task}/${experiment}`), so the experiment's name is a group.
