_target_: lightning.pytorch.Trainer
max_steps: ???            # set by the task's preset for the experiment (conf/preset)
accelerator: auto
devices: 1
precision: 32-true
log_every_n_steps: 50
val_check_interval: ???   # likewise
check_val_every_n_epoch: null
gradient_clip_val: null
enable_progress_bar: true
