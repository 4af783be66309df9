_target_: sn.tasks.schedules.constant
_partial_: true
