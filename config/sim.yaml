# The default configuration: a simulated cell (MuJoCo bin world, structured-light sensor model, UR5e with
# a suction cup) that runs on any machine with no hardware. See config/ur5e_realsense.yaml for a real cell,
# documented field by field.
cell:
  id: sim-cell-1
  data_dir: data/sim

camera:
  kind: sim
  width: 128
  height: 128
  fps: 30
  timeout_s: 2.0
  retries: 3
  intrinsics: {fx: 135.0, fy: 135.0, ppx: 63.5, ppy: 63.5, model: brown_conrady, coeffs: [0, 0, 0, 0, 0]}
  # Looking straight down from 0.9 m over the middle of the two bins: optical z = -base z.
  T_base_cam: {xyz: [0.45, 0.0, 0.9], rpy: [3.141592653589793, 0.0, 0.0]}
  # sensor: {baseline: 0.055, ...}  the structured-light model's parameters, each documented with its default
  # in sim_drivers/config.py (SensorParams); the defaults model a RealSense D415

arm:
  kind: sim  # encoder_noise_rad: joint encoder noise (std, rad), 1e-5 by default
  home_q: [2.8409, -1.6955, 1.9129, -1.7882, -1.5708, -1.8715]  # tool down, 0.25 m above the middle of the bins
  # Every capture is taken here, after the motion ends: tooltip at (0.25, 0, 0.45), folded back over the
  # base, out of the view of the camera above the bins (cell check-config tests it; or {pose: {xyz, rpy}}).
  camera_clear: {q: [2.5792, -2.1569, 1.6714, -1.0853, -1.5708, -2.1332]}
  capture_ahead: true  # after a carry, capture at the place bin when the arm is out of the pick bin's view
  reuse_after_miss: 3  # a missed poke's frame serves up to 3 more pokes, each 0.08 m or more from those made on it
  reuse_radius: 0.08   # (cell/frame_reuse.py; 0: a fresh frame for every poke)

gripper:
  kind: sim
  cup_diameter: 0.034
  compression: 0.004
  seal_wait_s: 0.35  # the loop waits this long at contact for the seal (the vacuum needs sim.vacuum_rise_s)
  blowoff_output: null  # the simulated cup lets go at once when its valve closes

robot:
  model: ur5e
  tool_offset: [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]  # suction tool: 150 mm along the flange z axis

bins:
  pick:
    pose: {xyz: [0.45, -0.2, 0.0], rpy: [0, 0, 0]}
    size: [0.30, 0.34, 0.12]
  place:
    pose: {xyz: [0.45, 0.2, 0.0], rpy: [0, 0, 0]}
    size: [0.30, 0.34, 0.12]

safety:
  workspace: {min: [0.20, -0.42, -0.005], max: [0.72, 0.42, 0.60]}
  max_speed: 1.0
  max_acceleration: 3.0
  max_joint_speed: 2.0
  max_descent_speed: 0.1
  max_approach_speed: 0.25  # the depth-guided approach's fast part
  clearance: 0.08
  max_force: 60.0

policy:  # where to poke
  kind: random  # or uncertainty: poke where the promoted model is unsure (uncertainty_mix: 0.7, variance_floor: 2.5e-05)
  wall_margin: 0.03

descent:  # how to descend there
  speed: 0.05
  force_threshold: 15.0
  # fast to k sigmas + margin over the predicted surface, then the probe (config/ur5e_realsense.yaml has each field)
  approach: {guided: true, k: 3.0, margin: 0.01, speed: 0.15}  # 0.15 m/s: a fast part that overshoots stays under max_force

empty_bin:  # when the pick bin is empty
  after_failures: 20
  detection: any
  source: auto  # the depth criterion: the promoted model's depth and the sensor's must both say empty

retrain:
  every: 500

# The benchmark's recipe (cell/evaluation/benchmark.py PRESETS["standard"], docs/model-recipe.md), so that the model the
# daemon promotes is the one the benchmark measures: 10 epochs decaying to 5 % of lr, the last kept, J_V on
# log r^2, Z_hat a residual over the cup's footprint in the base frame with its +-6 mm band as inputs (cup_diameter:
# the gripper's; a store without the cell's geometry trains over the image disc's minimum instead). One thread on a 2-core
# cell: about 1 minute per 1,000 pokes per epoch, so ~12 minutes at 2,000 pokes, against ~80 minutes of poking
# between retrainings at retrain.every 500 (about 9.5 s a poke at config/ur5e_realsense.yaml's speeds).
training:
  backbone: small
  image_size: 64
  epochs: 10
  batch_size: 32
  lr: 0.003
  loss: mdbp
  var_target: log_r2
  use_depth: true
  prior: cup_world_residual
  prior_band: 0.006
  cup_diameter: 0.034
  restore_best: false

sim:
  seed: 0
  items: [config/items/consumer.yaml]
  n_items: [10, 16]
  auto_reset_after_swaps: 1
  early_retract_fraction: 0.05
  vacuum_rise_s: 0.15  # seal to vacuum switch (ejector, hose and switch: 50-300 ms in real cells)
