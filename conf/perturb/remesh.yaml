# New connectivity on the same surface (isotropic remeshing, boundaries kept). The ground truth
# follows by location: later frames of a fall, correspondence labels.
_target_: sn.geometry.perturb.Remesh
vertices: null   # null: each mesh's own vertex count (a new connectivity alone); else about this many
seed: 0
