# @package _global_
# Size preset 'paper': overrides stage sizes across the config.
preset_name: paper
