# A backbone constructor: the task calls it with in_channels and out_channels. The Dirac model
# with its operator learned from local geometry (sn/nn/operators/learned.py): Dirac's wiring, each
# face corner's quaternion coefficient computed by a small network of the block's own, from the
# corner's edges and the face's normal. The paper's conclusion (Sec. 7) asks whether Dirac is
# recovered; pattern, depth and width are the Dirac model's (conf/model/dirac.yaml: its blocks
# alternate with average pooling), so that the two differ only in the operator.
_target_: sn.nn.SurfaceNetwork
_partial_: true
name: learned
label: learned           # in tables and figures
pattern: [learned, average]
depth: 15
width: 128
# As Dirac's (conf/model/dirac.yaml): each block's face features replace the incoming ones.
face_update: replace
# Before each 1x1 linear layer: batch (BatchNorm, the paper's), graph (GraphNorm, per mesh, no
# running statistics) or layer (LayerNorm, per vertex). sn/nn/norms.py says what each computes.
norm: batch
