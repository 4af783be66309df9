# A backbone constructor: the task calls it with in_channels and out_channels.
_target_: sn.nn.SurfaceNetwork
_partial_: true
name: dirac
depth: 15
width: 128
