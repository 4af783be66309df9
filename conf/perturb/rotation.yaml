# A rigid turn of each test mesh (of every frame of a fall, alike) about its centroid; the
# ground truth turns with it.
_target_: sn.geometry.perturb.Rotation
kind: so3        # or vertical: about the data's up axis (z for the falls, data.up_axis for shapes)
seed: 0
