# The simulated cell driven through the real UR driver: `drivers.ur` (ur_rtde) talks to the UR controller
# emulator, whose UR5e pokes the MuJoCo bin world; the camera reads frames of that same world from the
# emulator. Start the emulator first, then the cell:
#   cell ur-emulator --config config/sim_ur.yaml --world bins
#   cell run --config config/sim_ur.yaml
cell:
  id: sim-ur-cell-1
  data_dir: data/sim_ur

camera:
  kind: ur_emulator  # frames from the emulator (arm.host, arm.emulator_port); the rest configures its sim camera
  width: 128
  height: 128
  fps: 30
  timeout_s: 2.0
  retries: 3
  intrinsics: {fx: 135.0, fy: 135.0, ppx: 63.5, ppy: 63.5, model: brown_conrady, coeffs: [0, 0, 0, 0, 0]}
  # Looking straight down from 0.9 m over the middle of the two bins: optical z = -base z.
  T_base_cam: {xyz: [0.45, 0.0, 0.9], rpy: [3.141592653589793, 0.0, 0.0]}
  sensor: {}  # the emulator's structured-light model (sim_drivers/config.py SensorParams: defaults)

arm:
  kind: ur
  host: 127.0.0.1  # the emulator listens on loopback only
  connect_retries: 5
  frequency_hz: 125.0  # RTDE rate: 8 ms between samples, 0.4 mm of descent at 0.05 m/s
  protective_stop_holdoff_s: 5.0  # as on a UR controller; the emulator enforces the same hold-off
  emulator_port: 30200
  payload_kg: 0.4  # the suction tool; the emulator hangs this mass on the flange, the driver sets it after each upload
  payload_cog: [0.0, 0.0, 0.06]  # its centre of gravity in the flange frame (m)
  use_upper_range_registers: false  # true when a fieldbus holds RTDE input registers 0-23
  home_q: [2.8409, -1.6955, 1.9129, -1.7882, -1.5708, -1.8715]  # tool down, 0.25 m above the middle of the bins
  # Every capture is taken here, after the motion ends: tooltip at (0.25, 0, 0.45), folded back over the
  # base, out of the view of the camera above the bins (cell check-config tests it; or {pose: {xyz, rpy}}).
  camera_clear: {q: [2.5792, -2.1569, 1.6714, -1.0853, -1.5708, -2.1332]}
  capture_ahead: true  # after a carry, capture at the place bin when the arm is out of the pick bin's view
  reuse_after_miss: 3  # a missed poke's frame serves up to 3 more pokes, each 0.08 m or more from those made on it
  reuse_radius: 0.08   # (cell/frame_reuse.py; 0: a fresh frame for every poke)

gripper:
  kind: ur
  cup_diameter: 0.034
  compression: 0.004
  valve_output: 0  # tool digital output 0 opens the suction valve
  tool_output: true
  vacuum_input: 0  # tool digital input 0: the vacuum switch, high at seal
  tool_input: true
  seal_threshold: 0.6
  seal_wait_s: 0.35  # the loop waits this long at contact for the seal (the emulator's vacuum needs sim.vacuum_rise_s)
  seal_latency_s: 0.15  # seal to switch: the emulator's vacuum_rise_s; a seal stop's joint angles are back-dated by it
  blowoff_output: 1  # tool digital output 1 opens the blow-off valve: the emulator's vacuum falls faster
  release_s: 0.1  # blow-off open this long after the suction valve closes at the place bin
  release_timeout_s: 0.5  # the seal must read gone within this, or the cell pauses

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
  # 20 mm under the bin floors: a real arm stops a few millimetres past its force threshold (RTDE latency
  # plus braking), and the cell must still be allowed to lift it out again.
  workspace: {min: [0.20, -0.40, -0.02], max: [0.66, 0.40, 0.60]}
  max_speed: 1.0
  max_acceleration: 3.0
  max_joint_speed: 2.0
  max_descent_speed: 0.1
  clearance: 0.2  # travel 0.32 m up: the emulated arm really sweeps through what stands in its way
  max_force: 60.0

policy:  # where to poke
  kind: random
  wall_margin: 0.03

descent:  # how to descend there
  speed: 0.1
  force_threshold: 15.0

empty_bin:  # when the pick bin is empty
  after_failures: 8
  detection: any

retrain:
  every: 500

training:
  backbone: small
  image_size: 64
  epochs: 20
  batch_size: 32
  loss: mdbp
  use_depth: true

sim:
  seed: 0
  items: [config/items/consumer.yaml]
  n_items: [10, 16]
  auto_reset_after_swaps: 4
  early_retract_fraction: 0.05
  vacuum_rise_s: 0.15  # the emulator's vacuum: seal to switch (ejector, hose and switch: 50-300 ms in real cells)
