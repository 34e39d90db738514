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
adaptive:
  s0_size: 2000
  capacity: 400
