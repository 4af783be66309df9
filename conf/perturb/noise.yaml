# Gaussian offsets along the vertex normals, drawn once per mesh and carried by every frame.
_target_: sn.geometry.perturb.Noise
sigma: 0.2       # in mean edge lengths (a choice: visible, well under the label tolerance of 0.5)
seed: 0
