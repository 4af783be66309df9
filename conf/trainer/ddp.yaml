# Lightning DDP: every GPU of the node (or several nodes with num_nodes); on CPU, processes
# with gloo: trainer=ddp trainer.accelerator=cpu trainer.devices=2.
defaults:
  - default
  - _self_
accelerator: auto
devices: -1
strategy: ddp
