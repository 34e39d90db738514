# SAC-RCBF baseline (Emam, Abdalla, Sheikhi, Egerstedt, Sekhavat 2022, "Safe reinforcement
# learning using robust control barrier functions"): SAC with a robust CBF safety layer on the
# known dynamics. spvt_rl.trainers.sac_rcbf; sizes (total steps, steps per batch) are in `train:`.
# Differs from the original: the layer is the closed-form projection of a one-dimensional
# constraint (no QP solver; bicycle tasks only), the actor starts from the anchor, and the
# network also learns the layer's corrections (distill_weight) because verify/evaluate check
# the image network alone (the layer needs the true state).
kind: sac_rcbf
lr: 3.0e-4              # critics and temperature: SAC (Haarnoja et al. 2018) / the RCBF paper
actor_lr: 1.0e-5        # the actor holds the anchor's weights (ours): at 3e-5, 4000 steps of SAC from
                        # the lane anchor lost 60% of its return; at 1e-5, 17%
critic_warmup_batches: 2   # batches that fit only the critics before the actor moves (ours)
gamma: 0.99
tau: 0.005              # target-critic soft update
alpha_init: 0.1         # entropy temperature (learned, target entropy -|A|)
batch_size: 256
buffer_size: 100000
updates_per_batch: 50   # gradient steps per collected batch (train.frames_per_batch steps)
init_scale: 0.1         # exploration std around the anchor's action
critic_hidden: [256, 256]
num_envs: 8
obs: camera             # camera | generator
max_grad_norm: 1.0
distill_weight: 1.0     # x |pi(o) - cbf(s, pi(o))|^2 (0: plain SAC-RCBF)
cbf:                    # spvt_rl.tasks.cbf.PathFollowingCBF
  gamma: 0.1            # h(s') >= (1 - gamma) h(s)
  lookahead_s: 0.5      # h(s) = beta (1 - margin) - |d + T v sin(psi)|
  margin: 0.05          # robust margin, a share of beta
