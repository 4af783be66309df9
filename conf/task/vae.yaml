# @package _global_
# The height-field VAE on MeshMNIST (Secs. 5 and 6.1). `model` picks the backbone of both
# the encoder and the decoder.
defaults:
  - /data: meshmnist
  - /schedule: constant   # Sec. 6.1 names no schedule: Adam at lr 1e-3 throughout
  - _self_

task:
  _target_: sn.tasks.vae.HeightFieldVAE
  latent: 100             # as in the reference code (the paper does not say)
  # The paper says "10 ResNet-v2 blocks" for the encoders and decoders, the reference code
  # builds 5 in each; we follow the code. The presets set model.depth (5), which both follow.
  encoder_depth: ${model.depth}
  decoder_depth: ${model.depth}
  kl_warmup_steps: 0      # the KL weight rises linearly to 1 over these steps (the presets set it)
  pictured_meshes: 8      # test meshes shown in TensorBoard at each validation (0: none)
