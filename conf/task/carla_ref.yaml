# The SPVT authors' CARLA lane-following models (generator, anchor, initial states); no renderer.
# reference_dir: the folder with mlp_generator.pth, pid_controller.pth, carla_states.pt,
# relative to the current directory (or set SPVT_REFERENCE_DIR).
name: carla_ref
reference_dir: ${oc.env:SPVT_REFERENCE_DIR,../shared/reference/spvt_carla}
params:
  reference_dir: ${task.reference_dir}
  speed: 5.0          # m/s
  wheelbase: 2.5      # m
  dt: 0.05            # s
  beta: 0.8           # |d| < beta m is safe
  max_steer_deg: 30.0 # controller output a in [-1, 1] -> phi = a * 30 degrees
verify:
  k_max: 50           # the authors report K up to 50
quick:               # preset=quick keeps the paper's verification size (no generator to train)
  verify_n: 2000
  verify_k_max: 50
