# Constant for 60k steps, then halved every 10k steps (110k steps in all).
_target_: sn.tasks.schedules.step_halving
_partial_: true
constant_steps: 60000
every: 10000
factor: 0.5
