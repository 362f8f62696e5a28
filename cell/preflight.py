"""What `cell run` and `cell check-config` refuse before anything moves.

`check_config` refuses a configuration whose own numbers break the safety rules (`cell.safety`: the workspace,
the bins' rims, the speed and force limits), and one whose pick loop could not work inside them (no room to poke
between the walls, a probe that leaves the workspace, a corner the arm cannot reach tool-down, a simulated camera
that sees no bin). `preflight` adds everything else `cell run` builds before it opens hardware (the robot model,
the drivers, the trainer's settings): `cell check-config`.
"""

from __future__ import annotations

import numpy as np

from cell.config import Config
from cell.safety import FLOOR_SLACK, TOOL_DOWN, SafetyLimits, bin_box, tool_down_angle
from drivers.base import SafetyViolation

# m further out (from the base's axis) that a workspace corner must still be reachable tool-down: an arm stretched
# to its reach is at a singularity, where a controller refuses linear moves (or crawls through them).
REACH_MARGIN = 0.03


def check_config(cfg: Config, robot=None) -> list[str]:
    """Reasons this config is unsafe to run (empty when it is fine)."""
    problems: list[str] = []
    limits = SafetyLimits(cfg)
    ws = limits.workspace
    for name, b in (("bins.pick", cfg.bins.pick), ("bins.place", cfg.bins.place)):
        if any(abs(a) > 1e-9 for a in b.pose.rpy[:2]):
            problems.append(f"{name}.pose.rpy: a bin may only be turned about z (roll and pitch 0, yaw free), "
                            f"got {list(b.pose.rpy)}")
        box = bin_box(b)
        if not all(ws.contains(p) for p in box.corners()):
            problems.append(f"{name}: bin volume {box.lo.tolist()}..{box.hi.tolist()} (yaw {box.yaw:g} rad) "
                            f"leaves the workspace")
    if limits.travel_z > ws.hi[2]:
        problems.append(f"safety.clearance: travel height {limits.travel_z:.3f} m is above the workspace top {ws.hi[2]}")
    if cfg.descent.speed > cfg.safety.max_descent_speed:
        problems.append(f"descent.speed: {cfg.descent.speed} exceeds safety.max_descent_speed "
                        f"{cfg.safety.max_descent_speed}")
    if cfg.descent.force_threshold > cfg.safety.max_force:
        problems.append(f"descent.force_threshold: {cfg.descent.force_threshold} N exceeds safety.max_force")
    problems += _check_approach(cfg)
    pick, place = bin_box(cfg.bins.pick), bin_box(cfg.bins.place)
    if pick.overlaps_xy(place):
        problems.append("bins: the pick and place bins overlap")
    cam = np.asarray(cfg.camera.T_base_cam.xyz, float)
    if ws.contains(cam):
        problems.append(f"camera.T_base_cam: the camera at {cam.tolist()} is inside the workspace (the arm could hit it)")
    if limits.s.clearance < cfg.gripper.max_item_height:
        problems.append(f"safety.clearance: {limits.s.clearance} m over the rims leaves no room for a held item hanging "
                        f"gripper.max_item_height {cfg.gripper.max_item_height} m below the cup: every carry would be refused")
    if robot is not None:
        q_home = np.asarray(cfg.arm.home_q, float)
        home = robot.fk(q_home)[:3, 3]
        if not robot.within_limits(q_home):
            problems.append(f"arm.home_q: {list(cfg.arm.home_q)} is outside the robot's joint limits")
        elif not ws.contains(home):
            problems.append(f"arm.home_q: the home pose puts the tooltip at {np.round(home, 3).tolist()}, outside the workspace")
        problems += _check_tool_down("arm.home_q", robot.fk(q_home), cfg)
        problems += _check_reach(cfg, limits, robot)
        problems += _check_camera_clear(cfg, limits, robot)
    problems += _check_pokes(cfg, limits)
    return problems


def _check_approach(cfg: Config) -> list[str]:
    """The depth-guided approach (descent.approach): its fast part within its limit, and a stand-off that is over
    the predicted surface, not under it (a negative k or margin aims the fast part into what it predicts)."""
    a, s = cfg.descent.approach, cfg.safety
    problems = []
    if a.speed > s.max_approach_speed:
        problems.append(f"descent.approach.speed: {a.speed} m/s exceeds safety.max_approach_speed {s.max_approach_speed}")
    if s.max_approach_speed > s.max_speed:
        problems.append(f"safety.max_approach_speed: {s.max_approach_speed} m/s exceeds safety.max_speed {s.max_speed}")
    if a.k < 0:
        problems.append(f"descent.approach.k: {a.k} is negative: the stand-off would be below the predicted surface")
    if a.margin < 0:
        problems.append(f"descent.approach.margin: {a.margin} m is negative: the stand-off would be below the predicted "
                        "surface")
    return problems


def _check_tool_down(field: str, T: np.ndarray, cfg: Config) -> list[str]:
    """The loop's Cartesian moves are tool-down: one starting at `T` turns the tool by its angle from tool-down."""
    angle, tol = tool_down_angle(T[:3, :3]), cfg.safety.tool_down_tolerance
    if angle <= tol:
        return []
    return [f"{field}: the tool there is {np.degrees(angle):.1f} degrees from tool-down (safety.tool_down_tolerance "
            f"{tol} rad): the first Cartesian move would turn it that much (a half turn either way, wrapping the hose)"]


def _check_reach(cfg: Config, limits: SafetyLimits, robot) -> list[str]:
    """The robot model must reach the workspace: each corner of the box in some orientation (position IK), and,
    tool-down, each corner of its part up to travel height, where the loop's Cartesian moves go (IK from
    arm.home_q, the configuration they start from)."""
    from kinematics import IKError

    ws, home = limits.workspace, np.asarray(cfg.arm.home_q, float)
    top = min(limits.travel_z, ws.hi[2])
    far, down = [], []
    for corner in ws.corners():
        try:
            robot.ik_position(corner, home)
        except IKError:
            far.append(corner)
            continue
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = TOOL_DOWN, (corner[0], corner[1], min(corner[2], top))
        out = T.copy()
        out[:2, 3] *= 1 + REACH_MARGIN / max(float(np.linalg.norm(corner[:2])), 1e-6)
        try:
            robot.ik(out, robot.ik(T, home))
        except IKError:
            down.append(T[:3, 3])
    problems = []
    name = robot.name
    if far:
        p = max(far, key=lambda c: float(np.linalg.norm(c)))
        problems.append(f"safety.workspace: {len(far)} of its corners are beyond the {name}'s reach, e.g. "
                        f"{np.round(p, 3).tolist()} m ({np.linalg.norm(p):.3f} m from the base): shrink the box")
    if down:
        p = max(down, key=lambda c: float(np.linalg.norm(c)))
        problems.append(f"safety.workspace: the {name} cannot reach {len(down)} of its corners with the tool down and "
                        f"{REACH_MARGIN} m to spare (up to the travel height {top:.3f} m), e.g. {np.round(p, 3).tolist()} m "
                        f"({np.linalg.norm(p[:2]):.3f} m from the base's axis): shrink the box")
    return problems


def _check_camera_clear(cfg: Config, limits: SafetyLimits, robot) -> list[str]:
    """The camera-clear pose must be reachable, safe to move to from home (the run's first motion), and
    out of the camera's view of both bins (they swap roles): otherwise every frame shows the arm."""
    from kinematics import IKError
    from kinematics.arm_view import arm_hides_bin

    clear = cfg.arm.camera_clear
    if clear is None:
        return []
    home = np.asarray(cfg.arm.home_q, float)
    field = "arm.camera_clear.q" if clear.q is not None else "arm.camera_clear.pose"
    if clear.q is not None:
        q = np.asarray(clear.q, float)
        if not robot.within_limits(q):
            return [f"{field}: {list(clear.q)} is outside the robot's joint limits"]
        path = np.array([robot.fk(home + t * (q - home))[:3, 3] for t in np.linspace(0.0, 1.0, 21)])
    else:
        try:
            q = robot.ik(clear.pose.matrix(), home)
        except IKError as exc:
            return [f"{field}: the robot cannot reach it from arm.home_q ({exc})"]
        a, b = robot.fk(home)[:3, 3], robot.fk(q)[:3, 3]
        path = a + np.linspace(0.0, 1.0, 21)[:, None] * (b - a)
    problems = _check_tool_down(field, robot.fk(q), cfg)
    turn, s = abs(float(q[5] - home[5])), cfg.safety
    if turn > s.max_wrist_turn:
        problems.append(f"{field}: the move from arm.home_q turns wrist 3 by {turn:.3f} rad, more than "
                        f"safety.max_wrist_turn {s.max_wrist_turn} (the tool's hose wraps round the wrist)")
    try:
        limits.check_points(path, "the move from arm.home_q")
    except SafetyViolation as exc:
        problems.append(f"{field}: {exc}")
    T_base_cam = cfg.camera.T_base_cam.matrix()
    for name, b in (("bins.pick", cfg.bins.pick), ("bins.place", cfg.bins.place)):
        if arm_hides_bin(robot, q, T_base_cam, b.pose.matrix(), b.size, cfg.arm.view_margin):
            tip = np.round(robot.fk(q)[:3, 3], 3).tolist()
            problems.append(f"{field}: the arm there (tooltip at {tip} m) covers part of {name} in the view of the "
                            f"camera at camera.T_base_cam: fold it back out of the camera's view")
    return problems


def _check_pokes(cfg: Config, limits: SafetyLimits) -> list[str]:
    """The pick loop's own motions must pass the rules above: a poke anywhere the policy may choose, and
    the probe down to just under the floor. Otherwise every (or every n-th) poke is refused at run time."""
    problems: list[str] = []
    ws, p, r = limits.workspace, cfg.policy, limits.cup_radius
    for name, b in (("bins.pick", cfg.bins.pick), ("bins.place", cfg.bins.place)):
        box = bin_box(b)
        inner = min(b.size[0], b.size[1])
        if 2 * p.wall_margin >= inner:
            problems.append(f"policy.wall_margin: {p.wall_margin} m from each wall leaves nothing of {name} "
                            f"({inner} m across) to poke")
        floor = box.lo[2] - cfg.gripper.compression  # the probe ends the compression under the floor
        if floor < ws.lo[2] - 1e-9:
            problems.append(f"gripper.compression: the probe descends to z {floor:.4f} m in {name}, below the "
                            f"workspace floor safety.workspace.min z {ws.lo[2]} m: every poke would be refused")
    if cfg.gripper.compression > FLOOR_SLACK:
        problems.append(f"gripper.compression: {cfg.gripper.compression} m under a bin floor is deeper than the "
                        f"safety rules allow ({FLOOR_SLACK} m): every poke would be refused")
    if p.wall_margin < r - 1e-9:
        problems.append(f"policy.wall_margin: {p.wall_margin} m is less than the suction cup's radius "
                        f"(gripper.cup_diameter / 2 = {r} m): pokes near a wall would be refused")
    problems += _check_flange(cfg)
    problems += _check_camera_view(cfg)
    problems += _check_bins_in_depth_view(cfg)
    return problems


def _check_flange(cfg: Config) -> list[str]:
    """The arm above the cup: tool-down, the flange sits robot.tool_offset's length over the tooltip, and must stay
    over the bins' rims at the probe's deepest (the compression under a floor). The flange and the wrist are wider
    than the cup (a UR5e's flange is 63 mm across) and the config holds no more of their shape, so below a rim they
    could strike the wall beside a poke whose cup clears it (cell.approach.wall_gap checks the cup alone)."""
    from kinematics.transforms import rotvec_to_matrix

    offset = np.asarray(cfg.robot.tool_offset, float)
    over = float((rotvec_to_matrix(offset[3:]).T @ offset[:3])[2])  # the flange's height over the tooltip, tool-down
    problems = []
    for name, b in (("bins.pick", cfg.bins.pick), ("bins.place", cfg.bins.place)):
        box = bin_box(b)
        below = box.hi[2] - (box.lo[2] - cfg.gripper.compression + over)
        if below > 1e-9:
            problems.append(f"robot.tool_offset: the flange, {over:.3f} m over the tooltip, comes {below:.3f} m below the "
                            f"rim of {name} when the probe reaches its floor (its depth {b.size[2]} m): the wrist, "
                            "wider than the cup, could strike a wall; a longer tool or a shallower bin")
    return problems


def _check_bins_in_depth_view(cfg: Config) -> list[str]:
    """A real camera with its datasheet's depth field of view (camera.depth_fov_deg) must hold every corner of
    both bins inside its depth image, with a margin (kinematics.camera.view_problem); the driver checks again at
    connect with the intrinsics the camera reports."""
    c = cfg.camera
    fov = getattr(c, "depth_fov_deg", None)
    if fov is None:
        return []
    from kinematics.arm_view import bins_view_points
    from kinematics.camera import intrinsics_from_fov, view_problem

    model = intrinsics_from_fov(c.width, c.height, *fov)
    problem = view_problem(bins_view_points(cfg.bins), c.T_base_cam.matrix(), model,
                           f"the depth image of camera.depth_fov_deg {list(fov)}")
    if problem is None:
        return []
    return [f"camera.T_base_cam: {problem}: turn the camera about its optical axis so the bins lie along the image's "
            "wide side, or raise it"]


def _check_camera_view(cfg: Config, n: int = 9) -> list[str]:
    """With the camera's intrinsics in the config (simulated cameras), each bin's floor must be in view:
    a camera that sees no bin leaves the policy no pixel to poke and the empty-bin check swapping forever."""
    c = cfg.camera
    if getattr(c, "intrinsics", None) is None:
        return []  # a real camera reports its intrinsics only once connected (its section has none)
    from kinematics import Intrinsics
    i = c.intrinsics
    cam = Intrinsics(c.width, c.height, i.fx, i.fy, i.ppx, i.ppy, model=i.model, coeffs=tuple(i.coeffs))
    T_cam_base = np.linalg.inv(c.T_base_cam.matrix())
    margin = max(cfg.policy.wall_margin, cfg.gripper.cup_diameter / 2)
    problems = []
    for name, b in (("bins.pick", cfg.bins.pick), ("bins.place", cfg.bins.place)):
        box = bin_box(b)
        h = box.half_xy - margin
        if np.any(h < 0):
            continue  # no room to poke: reported above
        gx, gy = np.meshgrid(np.linspace(-h[0], h[0], n), np.linspace(-h[1], h[1], n))
        xy = box.from_local_xy(np.column_stack([gx.ravel(), gy.ravel()]))
        pts = np.column_stack([xy, np.full(n * n, box.lo[2])])
        pc = pts @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
        with np.errstate(invalid="ignore", over="ignore"):
            uv = cam.project(pc)
            seen = (pc[:, 2] > 0) & np.all((uv >= 0) & (uv <= [c.width - 1, c.height - 1]), axis=1)
        if not seen.any():
            problems.append(f"camera.T_base_cam: the camera does not see the floor of {name} (its image would "
                            f"hold no pixel to poke there, and the bin would look empty forever)")
    return problems


# ---------------------------------------------------------------------------------------- preflight
# Where a driver-construction error that names no field comes from, by the module that raised it.
_DRIVER_FIELDS = {"sim_drivers.items": "sim.items", "sim_drivers.sensor": "camera.sensor", "sim_drivers.world": "sim"}
_SECTIONS = ("cell", "camera", "arm", "gripper", "robot", "bins", "safety", "policy", "descent", "empty_bin", "training", "retrain",
             "sim")


def _why(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return " ".join(str(exc).split()) or type(exc).__name__


def _lines(exc: BaseException, field: str) -> list[str]:
    """One problem a line, each starting with a dotted path: a multi-line error (a ConfigError, one line a
    problem) gives its lines; a message that names no field gets `field`."""
    text = str(exc).strip()
    items = [line.strip() for line in text.splitlines() if line.strip()] if "\n" in text else []
    out = []
    for line in items or [_why(exc)]:
        head = line.split(" ", 1)[0].rstrip(":")
        named = head.split(".", 1)[0] in _SECTIONS and "." in head
        out.append(line if named else f"{field}: {line}")
    return out


def _missing_sdk(exc: BaseException) -> bool:
    while exc is not None:
        if isinstance(exc, ImportError):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def preflight(cfg: Config) -> tuple[list[str], list[str]]:
    """Everything `cell run` checks and builds before it opens hardware, as (problems, notes): the robot
    model, `check_config`, the files the drivers and the trainer will read, the training settings the
    trainer will refuse, and the drivers themselves, constructed (the simulated world is built; nothing
    is connected) and closed again. Each problem starts with a field's dotted path. A note is what this
    machine cannot check (a driver's SDK that is not installed here)."""
    from pathlib import Path

    from cell.hardware import build_hardware
    from kinematics import build_robot, robot_calibration

    problems: list[str] = []
    notes: list[str] = []
    robot, calibration_ok = None, True
    if cfg.robot.calibration is not None:
        try:
            robot_calibration(cfg.robot)
        except Exception as exc:
            problems += _lines(exc, "robot.calibration")
            calibration_ok = False
    if calibration_ok:
        try:
            robot = build_robot(cfg.robot)
        except Exception as exc:
            problems += _lines(exc, "robot.model")
    problems += check_config(cfg, robot)

    d = Path(cfg.cell.data_dir).expanduser()
    if d.exists() and not d.is_dir():
        problems.append(f"cell.data_dir: {d} exists and is not a directory")
    from cell.control import data_dir_problem
    problem = data_dir_problem(cfg.cell.data_dir)  # as `cell run` binds its socket: the path as given
    if problem:
        problems.append(problem)
    c = cfg.camera
    replay = "replay" in (c.kind, cfg.arm.kind, cfg.gripper.kind)
    recording = getattr(c, "recording", None)  # realsense and replay cameras
    if recording is not None and (replay or c.kind == "realsense"):
        rec = Path(recording).expanduser()
        if replay and not rec.is_dir():
            problems.append(f"camera.recording: {rec}: no such store directory")
        elif replay and not (rec / "store.sqlite").is_file():
            problems.append(f"camera.recording: {rec}: not a dataset store (no store.sqlite)")
        elif c.kind == "realsense" and not rec.is_file():
            problems.append(f"camera.recording: {rec}: no such recording file")
    t, r = cfg.training, cfg.retrain
    if r.enabled and t.pretrained is not None and not Path(t.pretrained).expanduser().is_file():
        problems.append(f"training.pretrained: {t.pretrained}: no such weights file")
    if r.enabled and r.command is None:  # the default trainer, model.train, refuses what TrainConfig does
        try:
            problems += t.problems()  # the schema's checks passed on load; these need model.network
        except ImportError as exc:
            notes.append(f"training: not checked: the trainer cannot be imported here ({_why(exc)})")

    if robot is None and any(p.startswith("robot.") for p in problems):
        notes.append("drivers: not built, the robot model failed")
        return problems, notes
    kinds = f"{c.kind} camera, {cfg.arm.kind} arm, {cfg.gripper.kind} gripper"
    try:
        hw = build_hardware(cfg, robot)  # the robot model built above, not a second one
    except Exception as exc:
        if _missing_sdk(exc):
            notes.append(f"drivers ({kinds}): not built: {_why(exc)}")
        else:
            field = _DRIVER_FIELDS.get(type(exc).__module__, f"camera.kind/arm.kind/gripper.kind ({kinds})")
            problems += _lines(exc, field)
    else:
        hw.close()
    return problems, notes
