# MLP cGAN generator for 8x16 images (paper: four hidden layers of 256, ReLU, Tanh output)
kind: mlp
latent_dim: null           # null: the task's latent dimension (10)
hidden: [256, 256, 256, 256]
init: orthogonal           # paper: orthogonal initialisation
quick_epochs: 12           # cGAN epochs at preset=quick (about 3 min for lane on 2 idle cores)
