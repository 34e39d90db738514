# Verification-friendly generator for 8x16 images: g(z, s) = MLP(s) + W z.
# The latent enters affinely (one linear map shared by all states), so the image is exactly
# affine in z at a fixed state and CROWN's bound through the generator loses nothing in z.
kind: additive
latent_dim: null           # null: the task's latent dimension (10)
hidden: [256, 256]
scene_activation: none     # tanh | none (none: generator + MLP controller form one ReLU chain)
init: orthogonal
anchor:                    # the anchor recipe that goes with this generator (not in its stage key)
  # pretrain.latent_width_weight: imitation + this x the first layer's latent width, so the
  # anchor's certificate depends on it (lane: +0.57 above the dynamics-only line; 0: vacuous);
  # a task may set its own (taxi: 0.1)
  latent_width_weight: ${oc.select:task.anchor.latent_width_weight,0.03}
gan:                       # the cGAN loss recipe that goes with this generator (read by gan.*;
  # gan.latent_range_weight: + this x the mean pixel range of W z over the latent box; a task
  # may set its own (minicity: 1)
  latent_range_weight: ${oc.select:task.gan.latent_range_weight,0.0}
quick:                     # preset=quick sizes for this generator
  epochs: 12
  invert_images: 500
  invert_steps: 200
