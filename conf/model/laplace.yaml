_target_: sn.nn.SurfaceNetwork
name: laplace
depth: 15
width: 128
