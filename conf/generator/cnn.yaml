# CNN cGAN generator for 64x64 images (paper's drone table: embedding 128, base 24 channels,
# 2 residual blocks, BatchNorm2d, ConvTranspose2d upsampling, Xavier uniform init)
kind: cnn
latent_dim: null           # null: the task's latent dimension (10)
embed_dim: 128
base_channels: 24
n_res_blocks: 2
n_upsample: 3
init: xavier_uniform
quick:                     # preset=quick sizes for this generator (64x64 CNN: CPU-heavy)
  epochs: 2                # cGAN epochs (minutes each on 2 cores)
  invert_images: 64        # held-out images inverted
  invert_steps: 100
