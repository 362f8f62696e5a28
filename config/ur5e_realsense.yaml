# A real cell: a UR5e with a suction tool, an overhead Intel RealSense D415 and two bins on a table.
# Every field is documented here; units are SI (metres, seconds, newtons, radians) unless stated.
# Validate your edits with:  cell check-config config/ur5e_realsense.yaml

cell:
  id: cell-01                 # name of this cell; stored with every record (letters, digits, _ . -)
  data_dir: /var/lib/dbp/cell-01  # the dataset store, logs, model registry and control socket live here

camera:
  kind: realsense             # sim | realsense | oak | replay | ur_emulator (each kind has its own fields)
  serial: null                # the camera's serial number (rs-enumerate-devices); null takes the only one
  width: 1280                 # colour resolution; depth is aligned to it
  height: 720
  fps: 15
  recording: null             # a .db3/.bag file to play instead of the live camera (bring-up, debugging)
  record_to: null             # live only: also record the stream to this .db3 file
  loop: false                 # recordings: start again at the end instead of stopping the cell
  timeout_s: 2.0              # a read with no frame for this long is a camera timeout
  retries: 3                  # timeouts retried with backoff before the cell pauses with a camera fault
  warmup_frames: 30           # frames dropped after connecting and after every reset, while the options below settle
  # Where the camera is, as T_base_cam (camera optical frame -> robot base frame): from hand-eye
  # calibration (kinematics.handeye). xyz in metres, rpy in radians, R = Rz(yaw) Ry(pitch) Rx(roll).
  # Looking straight down over the middle of the bins and turned a quarter turn about its optical axis, so the
  # image's wide side (the D415's 65 degrees) runs along base y, across both bins: optical z = -base z, x = +base y.
  T_base_cam: {xyz: [0.45, 0.0, 1.05], rpy: [3.141592653589793, 0.0, 1.5707963267948966]}
  depth_fov_deg: [65.0, 40.0]  # the datasheet's depth field of view (H x V): check-config checks the bins' corners
                              # lie inside the depth image; at connect the driver checks with the camera's own
  filters: {}                 # optional librealsense post-processing, e.g. {spatial: {filter_magnitude: 2}}
  # Sensor options, set at connect and again after every reset (the camera comes back with its defaults),
  # each checked against the camera's own range (rs-enumerate-devices -o lists them) and read back.
  # null leaves an option as the camera has it; auto turns its auto control on; a number locks it (auto off).
  # Locked, so that every frame of the dataset is taken alike; tune them once with realsense-viewer on a full bin.
  options:
    visual_preset: high_accuracy  # librealsense's D400 preset with a high confidence threshold: fewer wrong depths,
                              # more holes (high_density fills more and guesses more); custom | default | hand | ...
    laser_power: 360          # mW, the IR projector's power (D415: 0..360 in steps of 30): full, the dot pattern is the texture
    emitter: true             # the IR projector on: the structured light the depth needs on plain items
    depth_exposure: 20000     # us (1..165000): both IR imagers, locked; 20 ms, whole flicker periods of 50 Hz lights (60 Hz: 25000)
    exposure: 200             # colour sensor, in 0.1 ms (1..10000): 20 ms, locked likewise (60 Hz lights: 250)
    white_balance: 4600       # kelvin (2800..6500), locked: colours stay put under the cell's lights
  # An OAK instead (kind: oak) takes serial (its MxId), width, height, fps, timeout_s, retries, warmup_frames,
  # T_base_cam and depth_fov_deg as above (the smaller of its colour and stereo cameras' fields of view), and:
  #   ir_dot_projector: 0.5     # OAK-D Pro IR dots, intensity 0..1 (Luxonis' documented 0.5); null or 0 on an OAK-D
  #   ir_flood_light: null      # even IR light, 0..1: it fades the dots, leave it off for depth
  #   stereo_resolution: 800p   # the mono pair at its native 1280x800 (720p, 400p: coarser depth)
  #   stereo_preset: ROBOTICS   # depthai's StereoDepth preset, then: subpixel: true, lr_check: true,
  #                             # extended_disparity: false (true halves the minimum depth, ~0.7 m at 800p on an OAK-D)

arm:
  kind: ur                    # sim | ur | replay (each kind has its own fields)
  host: 192.168.1.10          # the UR controller's address (RTDE 30004, dashboard 29999, script 30003)
  connect_retries: 5          # connection attempts (with backoff) before giving up
  frequency_hz: 500.0         # RTDE control frequency (e-Series: 500)
  payload_kg: 0.4             # the tool's mass (weigh it): set with the TCP after every script upload
  payload_cog: [0.0, 0.0, 0.06]  # the tool's centre of gravity in the flange frame (m)
  use_upper_range_registers: false  # true when EtherNet/IP, PROFINET or MODBUS holds RTDE input registers 0-23
  home_q: [2.8409, -1.6955, 1.9129, -1.7882, -1.5708, -1.8715]  # tool down 0.25 m above the middle of the bins
  camera_clear: {q: [2.5792, -2.1569, 1.6714, -1.0853, -1.5708, -2.1332]}  # where every capture is taken: tool
                              # folded back over the base, out of the camera's view (or {pose: {xyz, rpy}})
  capture_ahead: true         # capture at the place bin after a carry when the arm is out of the pick bin's view
  reuse_after_miss: 3         # a missed poke's frame serves up to 3 more pokes (records: extra.frame_reused), each
  reuse_radius: 0.08          # this far (m, base x/y) or more from every poke made on it; 0 above: always a fresh frame
  view_margin: 0.02           # m around the arm's capsule proxies in that view test (and check-config's)

gripper:
  kind: ur                    # the suction valve and vacuum sensor are wired to the UR's IO
  cup_diameter: 0.034         # suction cup diameter
  compression: 0.004          # how far the cup compresses before seal or force stops the descent
  valve_output: 0             # digital output that opens the suction valve
  tool_output: true           # true: a tool digital output; false: a standard (cabinet) output
  vacuum_input: 0             # digital input that goes high when the vacuum switch sees a seal
  vacuum_analog_input: null   # or: the analog input of a vacuum sensor (0..10 V = 0..full vacuum)
  seal_threshold: 0.6         # with an analog sensor: vacuum fraction that counts as a seal
  seal_wait_s: 0.35           # wait at contact for the seal: ejector, hose and switch take 50-300 ms (measure yours)
  seal_latency_s: 0.0         # seal to switch, measured (0: not measured); a seal stop's joint angles are back-dated by it
  blowoff_output: null        # or: the digital output (same bank as valve_output) of a blow-off valve
  release_s: 0.1              # with a blow-off: how long it blows after the suction valve closes
  release_timeout_s: 0.5      # the seal must read gone this soon after release, or the cell pauses
  valve_active_low: false     # true: the suction valve opens with its output low (an inverting relay)
  vacuum_input_active_low: false  # true: the vacuum switch's input is low at seal (a normally-closed contact)
  max_item_height: 0.06       # the most a held item hangs below the cup (m): the guard keeps it over the rims
  item_mass_kg: 0.5           # a held item's mass (the heaviest you pick): added to the payload while it is held

robot:
  model: ur5e                 # ur5e | ur10e | ur5 (Universal Robots' DH) or a URDF path
  tool_offset: [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]  # TCP in the flange frame: x y z (m), rx ry rz (rotation vector)
  calibration: null           # the controller's calibration.conf, for the robot's own DH deltas

bins:                         # inner floor centre and inner size (x, y, z) of each bin, in the base frame
  pick:
    pose: {xyz: [0.45, -0.2, 0.0], rpy: [0, 0, 0]}   # a bin may be turned about z (yaw, rpy[2]); `cell teach bins` writes it
    size: [0.30, 0.34, 0.12]
  place:
    pose: {xyz: [0.45, 0.2, 0.0], rpy: [0, 0, 0]}
    size: [0.30, 0.34, 0.12]
  # max_item_height: 0.25      # m: the highest a pile of your items reaches over a floor; a nearer reading is a hole for
  #                            # training (model/geometry.py). Unset: 0.35 m

safety:                       # enforced in one place (cell/safety.py) before any command reaches the arm
  workspace: {min: [0.20, -0.42, -0.005], max: [0.72, 0.42, 0.60]}  # box the tooltip stays in (check-config: within reach)
  max_speed: 0.5              # tool speed limit (m/s)
  max_acceleration: 1.5       # tool acceleration limit (m/s^2)
  max_joint_speed: 1.0        # joint speed limit (rad/s)
  max_descent_speed: 0.08     # speed limit while probing for contact (m/s): the fastest whose peak contact force stayed
                              # within 60 % of max_force on every surface (docs/measurements.md, bench/probe_speed.py)
  clearance: 0.08             # travel height above the highest bin rim (m)
  max_force: 60.0             # the highest contact force threshold allowed (N)
  max_approach_speed: 0.15    # speed limit of the depth-guided approach's fast part, a guarded descent (m/s): a fast
                              # part that meets what model and sensor both missed (1-2 in 1,000 guided pokes, on clear
                              # clamshells) pushes 43.5 N at 0.15 m/s, 87.5 N at 0.25: over max_force (bench/probe_speed.py
                              # peak forces; issue 26's closed-loop runs, docs/results.md)
  max_joint_acceleration: 1.5 # joint moves' acceleration limit (rad/s^2); their tool speed keeps to max_speed
  max_wrist_turn: 1.5708      # the most wrist 3 may turn in one joint move (rad): the hose wraps round the wrist
  tool_down_tolerance: 0.05   # home_q and camera_clear hold the tool this close to tool-down (rad)

policy:                       # where to poke (the pixel of the pick bin)
  kind: random                # random (the paper's) | above_floor (favours pixels the sensor sees above the floor)
                              # | uncertainty (favours pixels where the promoted model is unsure; random until one is)
  uncertainty_mix: 0.7        # uncertainty: odds (1 - mix) * uniform + mix * the model's variance; 0 is random
  variance_floor: 2.5e-05     # uncertainty: added to every pixel's variance (m^2; (5 mm)^2): every pixel keeps some odds
  wall_margin: 0.03           # keep grasps this far from the bin walls
  floor_margin: 0.01          # above_floor: minimum height over the floor
  seed: 0                     # random seed of the policy

descent:                      # how to descend at the chosen pixel
  speed: 0.08                 # probing speed (must be <= safety.max_descent_speed); after a change run `cell calibrate tcp`
                              # and `cell gripper check` again: a force stop presses the cup further the faster it comes
  force_threshold: 15.0       # stop the descent at this TCP force (N)
  approach:                   # depth-guided: fast to a stand-off over the predicted surface, then the probe
    guided: true              # false: always the slow descent from travel height
    k: 3.0                    # the stand-off is k sigmas (of the promoted model's prediction) plus margin over it
    margin: 0.01              # m on top of k sigmas: room for the fast part to brake
    speed: 0.15               # the fast part (m/s, must be <= safety.max_approach_speed)
    max_sigma: 0.02           # a larger sigma (m) at the pixel takes the slow descent (0.03 overshot on glass)
    max_disagreement: 0.05    # the model this far (m) from the sensor's depth takes the slow descent (a hole: the model decides)
    wall_clearance: 0.01      # m the cup's rim keeps from a pick-bin wall's inner face, or the slow descent
    sensor_guided: false      # no model yet: true guides by the sensor's depth (it overshot on items it misreads)
    sensor_sigma: 0.02        # sensor_guided: the sensor's depth with this sigma (m); a hole or a mirror: the slow descent
    footprint_margin: 0.02    # m around the cup where the sensor's nearest reading also bounds the stand-off (model or sensor)

empty_bin:                    # when the pick bin is empty (then the bins swap roles)
  after_failures: 8           # this many failures in a row mean the pick bin is empty
  depth_tolerance: 0.01       # or: the bin region within this of the floor depth means empty
  detection: any              # failures | depth | any
  source: auto                # depth criterion by: auto (model and sensor both; no model: the sensor) | sensor | model

retrain:                      # when the daemon retrains (in its own process, beside the pick loop)
  enabled: true
  every: 500                  # retrain after this many new records
  threads: 0                  # the trainer's CPU threads; 0: all cores but one, which the pick loop keeps
  nice: 10                    # the trainer runs this much nicer than the daemon (0-19)

training:                     # what is trained (model/config.py TrainConfig; python -m model.train reads it too)
  backbone: resnet18          # small | resnet18 | resnet50 | resnet101
  image_size: 256             # training resolution (px, square)
  epochs: 20
  batch_size: 16
  lr: 0.001
  loss: mdbp                  # mdbp | lldbp
  use_depth: true             # RGB-D (true) or RGB only (false)
  device: auto                # auto | cpu | cuda
  pretrained: null            # a local backbone weights file (nothing is downloaded)
  crop_px: null               # or: train on crops this size (multiple of 32) around each poke at native resolution
  prior: none                 # none | cup_min_channel | cup_min_residual (the sensor's minimum over the cup's footprint)
