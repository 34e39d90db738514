# Curriculum over the safety-loss horizon K (paper: K from 4 to 10).
enabled: true
k_start: 4
k_end: 10
k_step: 1
ramp_fraction: 0.5   # K reaches k_end after this share of the epochs / updates
schedule: null       # or explicit [[first_epoch, K], ...]
