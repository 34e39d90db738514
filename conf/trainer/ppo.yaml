# PPO + safety (drone): ClipPPOLoss + GAE + SafetyLoss in one optimiser step.
# Sizes (total steps, steps per update, epochs per update, minibatches) are in `train:`.
kind: ppo
lr: 3.0e-4          # paper: 3e-4
clip_epsilon: 0.2   # paper: 0.2
gae_lambda: 0.95    # paper: 0.95
gamma: 0.99         # paper: 0.99
entropy_coeff: 1.0e-3
critic_coeff: 0.5
init_scale: 0.1     # exploration std around the anchor's action (learned)
max_grad_norm: 0.5
critic_hidden: [256, 256]
num_envs: 8
obs: camera         # camera | generator (observations from g with fresh z per step)
