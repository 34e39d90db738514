# Verification-friendly generator for 8x16 images: g(z, s) = MLP(s) + W z.
# The latent enters affinely (one linear map shared by all states), so the image is exactly
# affine in z at a fixed state and CROWN's bound through the generator loses nothing in z.
kind: additive
latent_dim: null           # null: the task's latent dimension (10)
hidden: [256, 256]
scene_activation: none     # tanh | none (none: generator + MLP controller form one ReLU chain)
init: orthogonal
quick:                     # preset=quick sizes for this generator
  epochs: 12
  invert_images: 500
  invert_steps: 200
