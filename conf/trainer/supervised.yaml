# Supervised SPVT (path following): lambda_1 L_perf + lambda_2 L_safety, Adam with cosine decay.
# Sizes (epochs, batch) are in `train:` (set by the presets); paper values in the comments.
kind: supervised
lr: 8.0e-5          # paper: 8e-5 -> 1e-5, cosine
lr_final: 1.0e-5
weight_decay: 0.0
max_grad_norm: 0.0  # 0: no gradient clipping
