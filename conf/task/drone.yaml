defaults:
  - override /generator@_global_.generator: cnn
  - override /trainer@_global_.trainer: ppo
name: drone
