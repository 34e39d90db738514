# @package _global_
# Size preset 'smoke': overrides stage sizes across the config.
preset_name: smoke
