# Drone (AirSim neighbourhood stand-in): a quadrotor hovering in front of an obstacle box.
# State: 12-state quadrotor [x, y, z, roll, pitch, yaw, vx, vy, vz, wx, wy, wz] (z up, SI);
# output a in [-1, 1]^4 -> thrust (a0 + 1) / 2 * f_max [N], torques a_i * max_torque_i [N m].
defaults:
  - override /generator@_global_.generator: cnn
  - override /trainer@_global_.trainer: ppo
name: drone
# CROWN intermediate bounds only for layers with at most this many unstable neurons; wider
# layers (the 64x64 generator's convolutions, thousands of neurons) keep their IBP bounds
# (sound, and what full CROWN there would cost: minutes per sample)
crown_max_neurons: 16
data_n: 20000
params:
  hover: [0.0, 0.0, 2.5]            # hover point [m]; the obstacle is 8 m ahead (+x)
  initial_half_width: [0.3, 0.3, 0.3, 0.05, 0.05, 0.05, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05]
  data_region: [[-3.0, 16.0], [-6.0, 6.0], [0.5, 8.0]]   # x, y, z of the wide half of the data
  data_tilt: 0.5                    # |roll|, |pitch| of the data states [rad]
  data_yaw: 0.6                     # |yaw| of the data states [rad]
  max_torque: [0.05, 0.05, 0.02]    # [N m]
  obstacle: [[8.0, -2.5, 0.0], [10.0, 2.5, 6.0]]   # axis-aligned box (lower, upper corner) [m]
  radius: 0.25                      # drone radius for the collision check [m]
  dt: 0.02                          # [s]
  episode_length: 200
  render_factor: 2                  # render 128x128, area-average to 64x64
