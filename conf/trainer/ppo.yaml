kind: ppo
