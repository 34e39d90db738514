# @package _global_
# Size preset 'quick': overrides stage sizes across the config.
preset_name: quick
train:                   # SPVT training (spvt_rl.train): a few minutes for lane
  epochs: 4
  batch_size: 32
  batches_per_epoch: 6
  total_steps: 4000
  frames_per_batch: 500
  ppo_epochs: 4
  minibatch_size: 125
  safety_batch_size: 8
curriculum:              # SPVT's final horizon (taxi: 40, its dynamics are slow)
  k_end: ${oc.select:task.quick.curriculum_k_end,10}
adaptive:
  s0_size: 2000
  capacity: 400
gan:                     # fit_generator: about 5 minutes for lane on 2 CPU cores
  epochs: ${oc.select:generator.quick.epochs,12}   # mlp: 12, cnn (drone): 2
  min_steps: 300         # minicity's 400 images: 300 fine-tuning updates, not 24
invert:
  restarts: 4
  steps: ${oc.select:generator.quick.invert_steps,200}
  max_images: ${oc.select:generator.quick.invert_images,500}
pretrain:                # anchor: about a minute for lane (imitation), minutes for the drone (PPO)
  n: ${data.n}           # reuse the generator's dataset (no second rendering)
  epochs: 40
  ppo:
    warmup_frames: 2000
    frames_per_batch: 2000
    epochs: 10
    total_frames: 20000
verify:                  # SPV: N = 200 states (Hoeffding margin 0.087 at delta 0.05), K <= 10;
  n: ${oc.select:task.quick.verify_n,200}          # a task may keep more (carla_ref: the
  k_max: ${oc.select:task.quick.verify_k_max,10}   # paper's N = 2000, K = 50)
