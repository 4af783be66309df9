# A backbone constructor: the task calls it with in_channels and out_channels. `model=<name>` picks
# a file of this group: the model is its file, its `pattern` the operator of each block
# (sn.nn.operators), repeated over the depth.
_target_: sn.nn.SurfaceNetwork
_partial_: true
name: mlp
label: MLP               # in tables and figures
# No operator: every block is per vertex (Table 1's receptive field 1).
pattern: [identity]
depth: 15
width: 128
# Before each 1x1 linear layer: batch (BatchNorm, the paper's), graph (GraphNorm, per mesh, no
# running statistics) or layer (LayerNorm, per vertex). sn/nn/norms.py says what each computes.
norm: batch
