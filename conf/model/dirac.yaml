_target_: sn.nn.SurfaceNetwork
name: dirac
depth: 15
width: 128
