_target_: sn.nn.SurfaceNetwork
name: pointcloud
depth: 15
width: 128
