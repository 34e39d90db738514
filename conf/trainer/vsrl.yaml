# VSRL baseline (Wu, Huang, Vorobeychik 2024, "Verified safe reinforcement learning for neural
# network dynamic models", NeurIPS): incremental K-step verification in the training loop, over
# the controller's complete input region (every image: no camera model). spvt_rl.trainers.vsrl.
# Sizes, lambdas and the curriculum (the incremental schedule) are SPVT's (`train:`, `loss:`,
# `curriculum:`). Differs from the original: the performance term is SPVT's L_perf instead of an
# RL return; the verifier is spvt-rl's CROWN; the controller reads images, not states.
kind: vsrl
lr: 8.0e-5
lr_final: 1.0e-5
weight_decay: 0.0
max_grad_norm: 0.0
max_input_dim: 1024      # larger inputs (drone: 4096 pixels) stop with a clear failure
