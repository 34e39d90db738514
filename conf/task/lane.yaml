# Lane following (CARLA towns 1-4 stand-in): a car in one of four MuJoCo towns.
# State (d [m], psi [rad], town_1..town_4 one-hot context); output a -> phi = a * max_steer [rad].
name: lane
data_n: 20000
params:
  speed: 5.0              # [m/s]
  wheelbase: 2.5          # [m]
  dt: 0.05                # [s]
  max_steer: 0.5235987755982988   # 30 degrees [rad]
  d_range: [-0.8, 0.8]    # [m]
  psi_range: [-0.15, 0.15]   # [rad]
  beta: 1.0               # safe while |d| < beta [m]
  expert_gains: [0.3, 1.5]   # phi = -(0.3 d + 1.5 psi): keeps the lane from the whole range
  towns: [1, 2, 3, 4]     # towns the initial states and images are drawn from
  episode_length: 200
  render_factor: 4
