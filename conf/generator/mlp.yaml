# MLP cGAN generator for 8x16 images (paper: four hidden layers of 256, ReLU, Tanh output)
kind: mlp
latent_dim: null           # null: the task's latent dimension (10)
hidden: [256, 256, 256, 256]
init: orthogonal           # paper: orthogonal initialisation
quick:                     # preset=quick sizes for this generator
  epochs: 12               # cGAN epochs (about 3 min for lane on 2 idle cores)
  invert_images: 500
  invert_steps: 200
