"""Training loops: cGAN generators, anchor controllers (imitation, PPO), SPVT."""
