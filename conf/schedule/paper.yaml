# Constant for 60k steps, then halved every 10k steps (110k steps in all); scaled
# to trainer.max_steps for shorter runs.
_target_: sn.tasks.schedules.step_halving
_partial_: true
total_steps: ${trainer.max_steps}
reference_steps: 110000
constant_steps: 60000
every: 10000
factor: 0.5
