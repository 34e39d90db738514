# RESPO baseline (Ganai, Gao, Herbert 2023, "Iterative reachability estimation for safe
# reinforcement learning", NeurIPS): PPO whose advantage switches between reward and cost by a
# learned reachability estimate p(s). spvt_rl.trainers.respo; sizes (total steps, steps per
# update, epochs, minibatch) are in `train:`. Differs from the original: PPO instead of their
# actor-critic, a scalar Lagrange multiplier instead of a state-dependent one, the critics read
# the true state (privileged, as in our PPO), and the actor starts from the anchor.
kind: respo
lr: 3.0e-4             # critics and p (PPO's usual 3e-4)
actor_lr: 3.0e-5       # the actor holds the anchor's weights: 10x slower (our choice)
critic_warmup_updates: 2   # updates that fit only the critics and p before the actor moves (ours)
clip_epsilon: 0.2
gae_lambda: 0.95
gamma: 0.99
reach_gamma: 0.99      # p(s) target c + (1 - c) reach_gamma p(s')
entropy_coeff: 1.0e-3
critic_coeff: 0.5
init_scale: 0.1        # exploration std around the anchor's action
max_grad_norm: 0.5
critic_hidden: [256, 256]
num_envs: 8
obs: camera            # camera | generator
cost_limit: 0.0        # allowed violations per step
lagrange:              # dual ascent on the violation rate above cost_limit
  init: 1.0
  lr: 5.0
  max: 100.0
