# A backbone constructor: the task calls it with in_channels and out_channels. Every block's
# operator is learned from local geometry (sn/nn/operators/learned.py): Dirac's wiring, with each
# face corner's quaternion coefficient computed by a small network of the block's own, from the
# corner's edges and the face's normal. The paper's conclusion (Sec. 7) asks whether Dirac is
# recovered; depth and width are Dirac's, for a like-for-like comparison.
_target_: sn.nn.SurfaceNetwork
_partial_: true
name: learned
pattern: [learned]
depth: 15
width: 128
# As Dirac's (conf/model/dirac.yaml): each block's face features replace the incoming ones.
face_update: replace
