# @package _global_
# The paper's scale (the default): the task's preset conf/preset/<task>/paper.yaml
# sets its length, e.g. 110k steps for the temporal task.
