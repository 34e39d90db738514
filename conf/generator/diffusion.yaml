# The generator ablation (the paper's appendix): a conditional diffusion model,
# g(s, z) = psi(z) denoised in `steps` deterministic DDIM steps (spvt_rl.models.diffusion);
# fitted by epsilon prediction with the `gan:` section's epochs, batch size and rates
# (spvt_rl.trainers.diffusion). Differs from the paper: psi is a fixed random linear map (not an
# autoencoder's decoder) and every step has its own small ReLU MLP noise predictor.
kind: diffusion
latent_dim: null           # null: the task's latent dimension (10)
hidden: [256, 256]         # per-step noise predictor
steps: 4                   # denoising steps (each is bounded; the looseness compounds)
init: default
anchor:                    # the anchor recipe with this generator: plain imitation
  latent_width_weight: 0.0
quick:
  epochs: 12
  invert_images: 500
  invert_steps: 200
