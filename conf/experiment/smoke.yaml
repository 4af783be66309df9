# @package _global_
# Tiny preset for tests: shrinks data and steps, keeps the configured depth and width.
# Its sizes are the task's own: conf/preset/<task>/smoke.yaml.
