"""The one place where motion is checked before it reaches a driver.

`SafeArm` wraps any `drivers.base.Arm`; the loop only ever holds the wrapper. Every commanded pose must
keep the tooltip inside the workspace box, and below the bins' rims only inside a bin (so the tool never
sweeps through a wall); every speed, acceleration and force threshold must be within the limits.
A configuration whose own numbers break those rules is refused before anything moves (`cell.preflight`).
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
    a tilted bin is refused by cell.preflight.check_config)."""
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
