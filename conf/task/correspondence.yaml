# @package _global_
# Dense shape correspondence with a Siamese Surface Network (the supplement's "Metric Learning
# for Dense Correspondence"): `model` picks the one backbone that embeds both shapes.
defaults:
  - /data: correspondence
  - /schedule: paper      # "following the setup in Experiment 6.2"
  - _self_

task:
  _target_: sn.tasks.correspondence.SiameseCorrespondence
  # d, the embedding size: the supplement's blocks have 128 features and it names no other
  # size for E, so the head keeps 128.
  features: 128
  chunk: 1024             # rows of E1 per block of logits: peak memory ~ chunk x N2, never N1 x N2
  pictured_pairs: 2       # test pairs shown in TensorBoard at each validation (0: none)
  # Per-vertex input: positions (the paper's), hks (heat kernel signature, intrinsic) or positions+hks.
  inputs: positions
  hks:                    # sn.geometry.spectral.HKSParams, used when inputs name hks
    eigenpairs: 64
    times: 16
