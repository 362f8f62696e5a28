"""The one place where motion is checked before it reaches a driver.

`SafeArm` wraps any `drivers.base.Arm`; the loop only ever holds the wrapper. Every commanded pose must
keep the tooltip inside the workspace box, and below the bins' rims only inside a bin (so the tool never
sweeps through a wall); every speed, acceleration and force threshold must be within the limits.
`check_config` refuses a configuration whose own numbers break those rules, before anything moves, and
one whose pick loop could not work inside them (no room to poke between the walls, a probe that leaves
the workspace, a simulated camera that sees no bin). `preflight` adds everything else `cell run` builds
before it opens hardware (the robot model, the drivers, the trainer's settings): `cell check-config`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cell.config import Config
from drivers.base import Arm, ContactResult, Gripper, SafetyViolation
from drivers.path import BlendedPath, PathError

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z along -base z: the suction cup points at the floor
PATH_STEP = 0.01  # m between checked points along a linear move
FLOOR_SLACK = 0.02  # m the compliant cup may go below a bin's floor (its compression plus braking)
# m further out (from the base's axis) that a workspace corner must still be reachable tool-down: an arm stretched
# to its reach is at a singularity, where a controller refuses linear moves (or crawls through them).
REACH_MARGIN = 0.03
JOINT_PATH_SAMPLES = 21  # configurations checked along a joint move (its tool path is not a line)


def tool_down_angle(R: np.ndarray) -> float:
    """The rotation (rad) from tool-down (TOOL_DOWN) to the tool orientation R: what a linear move from R to a
    tool-down pose turns the tool by (pi: a half turn, which a controller may take either way)."""
    c = (np.trace(TOOL_DOWN.T @ np.asarray(R, float)[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


@dataclass(frozen=True)
class Box:
    """A volume in the base frame: the box with corners `lo` and `hi` (m), turned by `yaw` (rad) about the
    vertical line through its centre. The workspace is axis-aligned (yaw 0); a bin may be rotated about z
    (its pose's yaw), so `lo[2]`/`hi[2]` are its floor and rim heights and `(lo + hi) / 2` its centre in
    base either way, and every in-plane test goes through `local_xy`."""

    lo: np.ndarray
    hi: np.ndarray
    yaw: float = 0.0

    @property
    def centre(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def half_xy(self) -> np.ndarray:
        return (self.hi[:2] - self.lo[:2]) / 2

    def local_xy(self, pts: np.ndarray) -> np.ndarray:
        """(N, 2) offsets of base-frame points (N, >=2) from the centre, along the box's own x and y."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = np.atleast_2d(pts)[:, :2] - self.centre[:2]
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])

    def from_local_xy(self, xy: np.ndarray) -> np.ndarray:
        """Base-frame (x, y) of offsets (N, 2) along the box's axes from its centre."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        xy = np.atleast_2d(xy)
        return self.centre[:2] + np.column_stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]])

    def inside_xy(self, pts: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which points (N, >=2) lie over the footprint shrunk by `margin` on every side (N bools)."""
        return np.all(np.abs(self.local_xy(pts)) <= self.half_xy - margin + 1e-9, axis=1)

    def contains(self, p: np.ndarray, margin: float = 0.0) -> bool:
        p = np.asarray(p, float)
        return bool(self.inside_xy(p, margin)[0] and self.lo[2] + margin - 1e-9 <= p[2] <= self.hi[2] - margin + 1e-9)

    def corners_xy(self) -> np.ndarray:
        """The footprint's four corners (4, 2) in base, in order around it."""
        h = self.half_xy
        return self.from_local_xy(np.array([[-h[0], -h[1]], [h[0], -h[1]], [h[0], h[1]], [-h[0], h[1]]]))

    def corners(self) -> np.ndarray:
        """The eight corners (8, 3) in base."""
        xy = self.corners_xy()
        return np.vstack([np.column_stack([xy, np.full(4, z)]) for z in (self.lo[2], self.hi[2])])

    def overlaps_xy(self, other: Box) -> bool:
        """Whether the two footprints overlap (separating axis test over both boxes' edges)."""
        a, b = self.corners_xy(), other.corners_xy()
        for yaw in (self.yaw, other.yaw):
            for axis in (np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])):
                pa, pb = a @ axis, b @ axis
                if pa.max() <= pb.min() + 1e-9 or pb.max() <= pa.min() + 1e-9:
                    return False
        return True


def bin_box(bin_cfg) -> Box:
    """Inner volume of a bin: `pose.xyz` is the centre of its floor, `pose.rpy` turns it about z (yaw only:
    a tilted bin is refused by check_config)."""
    c = np.asarray(bin_cfg.pose.xyz, float)
    sx, sy, sz = bin_cfg.size
    return Box(c + [-sx / 2, -sy / 2, 0.0], c + [sx / 2, sy / 2, sz], float(bin_cfg.pose.rpy[2]))


def cell_geometry(cfg: Config):
    """The cell's geometry as training reads it from the store's meta (model.geometry.META_KEY): both bins'
    inner boxes by the records' bin names (A: the config's pick bin, B: its place bin, as `SafetyLimits.bins`),
    the camera's pose and the tallest pile of items, where the config knows one."""
    from model.geometry import BinBox, CellGeometry

    def box(b) -> BinBox:
        (x, y, z), (sx, sy, sz) = b.pose.xyz, b.size
        return BinBox(float(x), float(y), sx / 2, sy / 2, float(b.pose.rpy[2]), float(z), float(z) + sz)

    return CellGeometry({"A": box(cfg.bins.pick), "B": box(cfg.bins.place)}, cfg.camera.T_base_cam.matrix(),
                        cfg.bins.max_item_height)


class SafetyLimits:
    """The workspace, the bins and the limits, from config."""

    def __init__(self, cfg: Config):
        s = cfg.safety
        self.workspace = Box(np.asarray(s.workspace.min, float), np.asarray(s.workspace.max, float))
        self.bins = {"A": bin_box(cfg.bins.pick), "B": bin_box(cfg.bins.place)}
        self.rim_z = max(b.hi[2] for b in self.bins.values())
        self.travel_z = self.rim_z + s.clearance
        self.cup_radius = cfg.gripper.cup_diameter / 2
        self.item_height = cfg.gripper.max_item_height
        self.holding = False  # an item hangs below the cup (the loop sets it from the lift to the release)
        self.s = s

    def check_point(self, p: np.ndarray, what: str) -> None:
        self.check_points(np.asarray(p, float)[None, :], what)

    def check_points(self, pts: np.ndarray, what: str) -> None:
        """Raise SafetyViolation naming the first point (N x 3, tooltip positions) that breaks a rule."""
        bad = ~np.all(np.isfinite(pts), axis=1)
        if bad.any():
            raise SafetyViolation(f"{what}: non-finite position {pts[np.argmax(bad)]}")
        ws = self.workspace
        out = ~np.all((pts >= ws.lo - 1e-9) & (pts <= ws.hi + 1e-9), axis=1)
        if out.any():
            p = pts[np.argmax(out)]
            raise SafetyViolation(f"{what}: tooltip {np.round(p, 3).tolist()} m is outside the workspace box "
                                  f"{ws.lo.tolist()}..{ws.hi.tolist()}")
        low = pts[:, 2] < self.rim_z
        if low.any():
            inside = np.zeros(len(pts), bool)
            for b in self.bins.values():
                inside |= self._inside_walls(b, pts)
            wall = low & ~inside
            if wall.any():
                p = pts[np.argmax(wall)]
                raise SafetyViolation(f"{what}: tooltip {np.round(p, 3).tolist()} m is below the bins' rim "
                                      f"({self.rim_z:.3f} m) but not inside a bin")
        if self.holding:
            self._check_held_item(pts, what)

    def _check_held_item(self, pts: np.ndarray, what: str) -> None:
        """The held item hangs up to gripper.max_item_height below the cup: outside the bins' footprints its
        bottom must clear the rims (over a bin it is inside the walls it came out of or goes into)."""
        low = pts[:, 2] - self.item_height < self.rim_z
        if not low.any():
            return
        over = np.zeros(len(pts), bool)
        for b in self.bins.values():
            over |= b.inside_xy(pts)
        bad = low & ~over
        if bad.any():
            p = pts[np.argmax(bad)]
            raise SafetyViolation(f"{what}: the held item (up to gripper.max_item_height {self.item_height} m below the "
                                  f"cup at {np.round(p, 3).tolist()} m) would pass below the bins' rim "
                                  f"({self.rim_z:.3f} m) outside a bin")

    def _inside_walls(self, b: Box, pts: np.ndarray) -> np.ndarray:
        """Inside the bin's (possibly rotated) walls with the cup's radius to spare, and no deeper than just
        under its floor (the compliant cup may compress a little below the floor's surface)."""
        return b.inside_xy(pts, self.cup_radius) & (pts[:, 2] >= b.lo[2] - FLOOR_SLACK)

    def check_segment(self, a: np.ndarray, b: np.ndarray, what: str) -> None:
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / PATH_STEP)))
        t = np.linspace(0.0, 1.0, n + 1)[:, None]
        self.check_points(a + t * (b - a), what)

    def check_speed(self, speed: float, acceleration: float, what: str, limit: float | None = None) -> None:
        limit = self.s.max_speed if limit is None else limit
        if not (0 < speed <= limit):
            raise SafetyViolation(f"{what}: speed {speed} is outside (0, {limit}]")
        if not (0 < acceleration <= self.s.max_acceleration):
            raise SafetyViolation(f"{what}: acceleration {acceleration} is outside (0, {self.s.max_acceleration}]")


class SafeArm(Arm):
    """An Arm that checks every command against `SafetyLimits` and forwards only safe ones."""

    def __init__(self, arm: Arm, limits: SafetyLimits, robot):
        self.arm, self.limits, self.robot = arm, limits, robot

    def connect(self) -> None:
        self.arm.connect()

    def close(self) -> None:
        self.arm.close()

    def joint_positions(self) -> np.ndarray:
        return self.arm.joint_positions()

    def tcp_pose(self) -> np.ndarray:
        return self.arm.tcp_pose()

    def joint_speeds(self) -> np.ndarray | None:
        return self.arm.joint_speeds()

    def tcp_force(self) -> np.ndarray:
        return self.arm.tcp_force()

    def is_protective_stopped(self) -> bool:
        return self.arm.is_protective_stopped()

    def recover(self) -> None:
        self.arm.recover()

    def hold_mass(self, kg: float) -> None:
        self.arm.hold_mass(kg)

    @property
    def held_kg(self) -> float:
        return self.arm.held_kg

    def move_to(self, pose: np.ndarray, speed: float, acceleration: float) -> None:
        pose = np.asarray(pose, float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise SafetyViolation(f"move_to: pose must be a finite 4x4 matrix, got shape {pose.shape}")
        self.limits.check_speed(speed, acceleration, "move_to")
        start, end = self.arm.tcp_pose()[:3, 3], pose[:3, 3]
        if self._is_retreat(start, end):
            # A real arm brakes a few mm past a force stop, possibly just outside the box: rising
            # straight back out of that overshoot must stay allowed, or the cell could never leave it.
            self.limits.check_point(end, "move_to")
        else:
            self.limits.check_segment(start, end, "move_to")
        self.arm.move_to(pose, speed, acceleration)

    def move_to_while(self, pose: np.ndarray, speed: float, acceleration: float, during) -> None:
        """A linear move checked as `move_to` is, whose driver calls `during()` while the arm moves."""
        pose = np.asarray(pose, float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise SafetyViolation(f"move_to: pose must be a finite 4x4 matrix, got shape {pose.shape}")
        self.limits.check_speed(speed, acceleration, "move_to")
        self.limits.check_segment(self.arm.tcp_pose()[:3, 3], pose[:3, 3], "move_to")
        self.arm.move_to_while(pose, speed, acceleration, during)

    def move_path(self, path, force_threshold: float | None = None, during=None) -> ContactResult | None:
        """A blended path (Arm.move_path), checked whole before the driver sees it: the blends as the controller
        takes them (drivers.path), every waypoint's speed and acceleration, and the tool's actual path (the blends'
        curves too) against the workspace, the walls and a held item's clearance, each error naming its waypoint.
        Only the last waypoint may lie below the bins' rim, straight under the one before it: a guarded descent
        (`force_threshold` within safety.max_force) at up to safety.max_approach_speed, as approach_until_contact's."""
        s, path = self.limits.s, list(path)
        start = self.arm.tcp_pose()
        try:
            bp = BlendedPath(start, path)
        except PathError as exc:
            raise SafetyViolation(str(exc)) from None
        rim = self.limits.rim_z
        for i, w in enumerate(path):
            end = np.asarray(w.pose, float)[:3, 3]
            what = f"move_path: waypoint {i} of {len(path)}"
            if end[2] >= rim:
                self.limits.check_speed(w.speed, w.acceleration, what)
                continue
            before = np.asarray(path[i - 1].pose, float)[:3, 3] if i else start[:3, 3]
            if i != len(path) - 1 or np.linalg.norm(end[:2] - before[:2]) > 1e-6:
                raise SafetyViolation(f"{what} at {np.round(end, 3).tolist()} m is below the bins' rim ({rim:.3f} m): only "
                                      "a path's last waypoint may be, straight under the one before it")
            if force_threshold is None or not (0 < force_threshold <= s.max_force):
                raise SafetyViolation(f"{what} goes down into a bin: it must be a guarded descent, force threshold "
                                      f"{force_threshold} N within (0, {s.max_force}] (safety.max_force)")
            self.limits.check_speed(w.speed, w.acceleration, what, s.max_approach_speed)
        segs = bp.segment_of_points()
        for i in range(len(path)):
            self.limits.check_points(bp.points[segs == i], f"move_path: on the way to waypoint {i}")
        return self.arm.move_path(path, force_threshold, during)

    def _is_retreat(self, start: np.ndarray, end: np.ndarray, overshoot: float = 0.02) -> bool:
        ws = self.limits.workspace
        vertical = np.linalg.norm(end[:2] - start[:2]) < 1e-3 and end[2] > start[2]
        just_below = ws.lo[2] - overshoot <= start[2] < ws.lo[2] and np.all(start[:2] >= ws.lo[:2]) \
            and np.all(start[:2] <= ws.hi[:2])
        return bool(vertical and just_below)

    def joint_move_speed(self, q: np.ndarray, speed: float | None = None) -> float:
        """The joint speed (rad/s, at most `speed`, safety.max_joint_speed by default) of a joint move from here to
        `q` whose tool keeps to safety.max_speed all the way (`move_joints` refuses a faster one)."""
        s = self.limits.s
        speed = s.max_joint_speed if speed is None else min(speed, s.max_joint_speed)
        peak = joint_move_tool_speed(self.robot, self.arm.joint_positions(), np.asarray(q, float), speed)
        return speed if peak <= s.max_speed else speed * s.max_speed / peak * 0.98  # 2 %: the joints read again

    def move_joints(self, q: np.ndarray, speed: float, acceleration: float) -> None:
        q = np.asarray(q, float)
        s = self.limits.s
        if q.shape != (self.robot.nq,) or not np.all(np.isfinite(q)):
            raise SafetyViolation(f"move_joints: q must be {self.robot.nq} finite angles, got {q}")
        if not self.robot.within_limits(q):
            raise SafetyViolation(f"move_joints: {np.round(q, 4).tolist()} is outside the robot's joint limits")
        if not (0 < speed <= s.max_joint_speed):
            raise SafetyViolation(f"move_joints: joint speed {speed} is outside (0, {s.max_joint_speed}]")
        if not (0 < acceleration <= s.max_joint_acceleration):
            raise SafetyViolation(f"move_joints: joint acceleration {acceleration} rad/s^2 is outside "
                                  f"(0, {s.max_joint_acceleration}] (safety.max_joint_acceleration)")
        q0 = self.arm.joint_positions()
        turn = abs(float(q[5] - q0[5]))
        if turn > s.max_wrist_turn:
            raise SafetyViolation(f"move_joints: wrist 3 would turn {turn:.3f} rad, more than safety.max_wrist_turn "
                                  f"{s.max_wrist_turn} (the tool's hose wraps round the wrist)")
        peak = joint_move_tool_speed(self.robot, q0, q, speed)
        if peak > s.max_speed:
            raise SafetyViolation(f"move_joints: at {speed} rad/s the tool would move at {peak:.3f} m/s, over "
                                  f"safety.max_speed {s.max_speed}")
        # A joint move's tool path is not a line: check the FK of intermediate configurations.
        path = np.array([self.robot.fk(q0 + t * (q - q0))[:3, 3] for t in np.linspace(0.0, 1.0, JOINT_PATH_SAMPLES)])
        self.limits.check_points(path, "move_joints")
        self.arm.move_joints(q, speed, acceleration)

    def descend_until_contact(self, speed: float, max_travel: float, force_threshold: float,
                              gripper: Gripper | None = None) -> ContactResult:
        s = self.limits.s
        if not (0 < speed <= s.max_descent_speed):
            raise SafetyViolation(f"descend_until_contact: speed {speed} is outside (0, {s.max_descent_speed}]")
        if not (0 < force_threshold <= s.max_force):
            raise SafetyViolation(f"descend_until_contact: force threshold {force_threshold} N is outside (0, {s.max_force}]")
        start = self.arm.tcp_pose()[:3, 3]
        self.limits.check_segment(start, start - [0.0, 0.0, max_travel], "descend_until_contact")
        return self.arm.descend_until_contact(speed, max_travel, force_threshold, gripper)

    def approach_until_contact(self, speed: float, max_travel: float, force_threshold: float) -> ContactResult:
        """The depth-guided approach's fast part: a guarded descent (force-stopped, the seal not watched) at up to
        safety.max_approach_speed, down to a stand-off over the predicted surface. The one place that speed is
        allowed: every other descent keeps to safety.max_descent_speed."""
        s = self.limits.s
        if not (0 < speed <= s.max_approach_speed):
            raise SafetyViolation(f"approach_until_contact: speed {speed} is outside (0, {s.max_approach_speed}] "
                                  "(safety.max_approach_speed)")
        if not (0 < force_threshold <= s.max_force):
            raise SafetyViolation(f"approach_until_contact: force threshold {force_threshold} N is outside (0, {s.max_force}]")
        if not (np.isfinite(max_travel) and max_travel > 0):
            raise SafetyViolation(f"approach_until_contact: travel {max_travel} m must be a positive number")
        start = self.arm.tcp_pose()[:3, 3]
        self.limits.check_segment(start, start - [0.0, 0.0, max_travel], "approach_until_contact")
        return self.arm.descend_until_contact(speed, max_travel, force_threshold, None)


def joint_move_tool_speed(robot, q0: np.ndarray, q1: np.ndarray, speed: float) -> float:
    """The tool's peak linear speed (m/s) on a joint move from q0 to q1 whose leading joint turns at `speed` rad/s
    (a UR moveJ: the joints start and arrive together, each at its share of the speed), over the sampled path."""
    d = np.asarray(q1, float) - np.asarray(q0, float)
    lead = float(np.max(np.abs(d)))
    if lead < 1e-3:  # a move of encoder noise (its direction is noise too): over before it gets up to speed
        return 0.0
    qd = speed * d / lead
    return max(float(np.linalg.norm(robot.jacobian(q0 + t * d)[:3] @ qd)) for t in np.linspace(0.0, 1.0, JOINT_PATH_SAMPLES))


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
