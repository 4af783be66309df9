# @package _global_
# Shape classification (SHREC-style; not in the paper): `model` picks the backbone over the
# vertices, whose features are averaged over each mesh and mapped linearly to the classes.
defaults:
  - /data: classification
  - /schedule: paper      # the paper's Adam schedule, as in Experiment 6.2
  - _self_

task:
  _target_: sn.tasks.classification.ShapeClassifier
  classes: ${data.shapes}  # one class per source mesh, in data.shapes' order
  features: 128            # per vertex, before the mean over the mesh and the linear head
