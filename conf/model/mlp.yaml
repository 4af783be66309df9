_target_: sn.nn.SurfaceNetwork
name: mlp
depth: 15
width: 128
