# No curriculum: the final horizon K (k_end) throughout (the paper's ablation).
defaults:
  - "on"
  - _self_
enabled: false
