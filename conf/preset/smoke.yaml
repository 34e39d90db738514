# @package _global_
# Size preset 'smoke': overrides stage sizes across the config.
preset_name: smoke
data:                    # collect: seconds
  n: 64
  preview_states: 3
  preview_omegas: 3
verify:
  n: 20
  k_max: 10
  chunk_size: 20
  threads: 1             # small bound passes: one thread is faster and steadier on a shared CPU
  falsify:
    samples: 4
    pgd_steps: 3
train:                   # SPVT training (spvt_rl.train): seconds
  epochs: 2
  batch_size: 8
  batches_per_epoch: 2
  total_steps: 64
  frames_per_batch: 32
  ppo_epochs: 1
  minibatch_size: 16
  safety_batch_size: 4
adaptive:
  s0_size: 32
  capacity: 8
gan:                     # fit_generator: seconds
  epochs: 2
  batch_size: 32
  preview_states: 3
  preview_samples: 3
invert:
  restarts: 2
  steps: 20
  max_images: 16
pretrain:                # anchor: seconds
  n: ${data.n}           # reuse the generator's dataset
  epochs: 3
  batch_size: 32
  rollout_episodes: 2
  rollout_steps: 20
  ppo:
    num_envs: 2
    warmup_frames: 32
    frames_per_batch: 32
    minibatch_size: 16
    epochs: 2
    total_frames: 64
evaluate:                # evaluate: seconds
  episodes: 4
  steps: 20
