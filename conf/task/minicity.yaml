# Mini city (F1Tenth stand-in): a 1:10 car on a printed road mat in a lab; lane task's ranges.
# State (d [m], psi [rad]); output a -> phi = a * max_steer [rad].
name: minicity
data_n: 400               # the paper's hand-labelled set
generator_finetune_from: lane   # as in the paper: fine-tune the lane generator on these images
anchor:                   # the anchor recipe (read by generator=additive's `anchor`)
  latent_width_weight: 2.0   # results/minicity/anchor.pt: +0.17 above the dynamics-only line
gan:                      # the cGAN recipe (read by generator=additive's `gan`)
  latent_range_weight: 1.0   # the bound-width term; without it and the anchor weight the
                             # imitation anchor is vacuous (results/minicity/default_cgan)
quick:                    # preset=quick: verify to K = 15, where the dynamics-only fraction
  verify_k_max: 15        # (every steering sequence safe) reaches 0
compare_table_ks: [5, 10, 12, 15]   # compare's table: the dynamics alone keep 67% safe to K = 10, none at 15
params:
  speed: 5.0              # the 1:10 car's 0.5 m/s in the states' full-scale units [m/s]
  wheelbase: 2.5          # its 0.25 m, likewise [m]
  dt: 0.05                # [s]
  max_steer: 0.4          # F1Tenth steering limit [rad]
  d_range: [-0.8, 0.8]    # [m]
  psi_range: [-0.15, 0.15]   # [rad]
  beta: 1.0               # [m]
  expert_gains: [0.8, 0.8]
  condition_pad: 4        # generator condition (d, psi, 0, 0, 0, 0): the lane generator's input size
  episode_length: 200
  render_factor: 4
