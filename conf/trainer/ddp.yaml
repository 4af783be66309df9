# Several GPUs on one node (or several nodes with num_nodes) with Lightning DDP.
defaults:
  - default
  - _self_
accelerator: gpu
devices: -1
strategy: ddp
