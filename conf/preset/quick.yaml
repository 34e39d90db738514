# @package _global_
# Size preset 'quick': overrides stage sizes across the config.
preset_name: quick
