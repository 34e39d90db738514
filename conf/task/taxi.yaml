# Taxi (X-Plane 11 TaxiNet stand-in): aircraft taxiing on a runway centreline; MuJoCo runway camera.
# State (d [m], psi [rad]); controller output a in [-1, 1] -> steering phi = a * max_steer [rad].
name: taxi
data_n: 20000             # default dataset size (data.n)
params:
  speed: 5.0              # ground speed [m/s]
  wheelbase: 5.0          # [m]
  dt: 0.05                # [s]
  max_steer: 0.5235987755982988   # 30 degrees [rad]
  d_range: [-10.0, 10.0]  # initial and data cross-track error [m]
  psi_range: [-0.5, 0.5]  # initial and data heading error [rad]
  beta: 12.5              # safe while |d| < beta [m]
  # the paper's TaxiNet law phi = -0.74 d - 0.44 psi (d in m, psi and phi in degrees), in SI:
  expert_gains: [0.012915436464758038, 0.44]
  episode_length: 200
  render_factor: 4        # render at 4x the 8x16 image and area-average
anchor:                   # the anchor recipe on taxi (read by generator=additive's `anchor`)
  latent_width_weight: 0.1   # 0.03 leaves taxi's anchor only 0.075 above the dynamics-only line
compare_table_ks: [10, 30, 50, 70]   # compare's table: every state verifies for any action
                          # up to K = 15, the horizons that tell controllers apart are longer
quick:                    # preset=quick: taxi's dynamics are slow (every state verifies to K = 15)
  verify_k_max: 70
  curriculum_k_end: 40
