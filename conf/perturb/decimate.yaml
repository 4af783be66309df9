# Shortest-edge collapses to midpoints (libigl) to a fraction of the vertices: a coarser, uneven mesh of the same shape.
_target_: sn.geometry.perturb.Decimate
fraction: 0.5
seed: 0
