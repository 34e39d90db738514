# @package _global_
# Size preset 'smoke': overrides stage sizes across the config.
preset_name: smoke
verify:
  n: 50
  k_max: 10
  chunk_size: 50
  falsify:
    samples: 4
    pgd_steps: 3
