# @package _global_
# CPU-sized (`make demo`): ≤ 15 min on 2 cores, data generation included.
# Its sizes are the task's own: conf/preset/<task>/quick.yaml.
