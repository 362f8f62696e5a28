"""The one place where motion is checked before it reaches a driver.

`SafeArm` wraps any `drivers.base.Arm`; the loop only ever holds the wrapper. Every commanded pose must
keep the tooltip inside the workspace box, and below the bins' rims only inside a bin (so the tool never
sweeps through a wall); every speed, acceleration and force threshold must be within the limits.
`check_config` refuses a configuration whose own numbers break those rules, before anything moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cell.config import Config
from drivers.base import Arm, ContactResult, Gripper, SafetyViolation

PATH_STEP = 0.01  # m between checked points along a linear move


@dataclass(frozen=True)
class Box:
    lo: np.ndarray
    hi: np.ndarray

    def contains(self, p: np.ndarray, margin: float = 0.0) -> bool:
        return bool(np.all(p >= self.lo + margin - 1e-9) and np.all(p <= self.hi - margin + 1e-9))


def bin_box(bin_cfg) -> Box:
    """Inner volume of an axis-aligned bin (the config's yaw must be 0: checked in check_config)."""
    c = np.asarray(bin_cfg.pose.xyz, float)
    sx, sy, sz = bin_cfg.size
    return Box(c + [-sx / 2, -sy / 2, 0.0], c + [sx / 2, sy / 2, sz])


class SafetyLimits:
    """The workspace, the bins and the limits, from config."""

    def __init__(self, cfg: Config):
        s = cfg.safety
        self.workspace = Box(np.asarray(s.workspace.min, float), np.asarray(s.workspace.max, float))
        self.bins = {"A": bin_box(cfg.bins.pick), "B": bin_box(cfg.bins.place)}
        self.rim_z = max(b.hi[2] for b in self.bins.values())
        self.travel_z = self.rim_z + s.clearance
        self.cup_radius = cfg.gripper.cup_diameter / 2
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

    def _inside_walls(self, b: Box, pts: np.ndarray) -> np.ndarray:
        """Inside the bin's walls with the cup's radius to spare, and no deeper than just under its floor
        (the compliant cup may compress a little below the floor's surface)."""
        r = self.cup_radius
        return (np.all((pts[:, :2] >= b.lo[:2] + r) & (pts[:, :2] <= b.hi[:2] - r), axis=1)
                & (pts[:, 2] >= b.lo[2] - 0.02))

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

    def tcp_force(self) -> np.ndarray:
        return self.arm.tcp_force()

    def is_protective_stopped(self) -> bool:
        return self.arm.is_protective_stopped()

    def recover(self) -> None:
        self.arm.recover()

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

    def _is_retreat(self, start: np.ndarray, end: np.ndarray, overshoot: float = 0.02) -> bool:
        ws = self.limits.workspace
        vertical = np.linalg.norm(end[:2] - start[:2]) < 1e-3 and end[2] > start[2]
        just_below = ws.lo[2] - overshoot <= start[2] < ws.lo[2] and np.all(start[:2] >= ws.lo[:2]) \
            and np.all(start[:2] <= ws.hi[:2])
        return bool(vertical and just_below)

    def move_joints(self, q: np.ndarray, speed: float, acceleration: float) -> None:
        q = np.asarray(q, float)
        if q.shape != (self.robot.nq,) or not np.all(np.isfinite(q)):
            raise SafetyViolation(f"move_joints: q must be {self.robot.nq} finite angles, got {q}")
        if not (0 < speed <= self.limits.s.max_joint_speed):
            raise SafetyViolation(f"move_joints: joint speed {speed} is outside (0, {self.limits.s.max_joint_speed}]")
        # A joint move's tool path is not a line: check the FK of intermediate configurations.
        q0 = self.arm.joint_positions()
        path = np.array([self.robot.fk(q0 + t * (q - q0))[:3, 3] for t in np.linspace(0.0, 1.0, 21)])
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


def check_config(cfg: Config, robot=None) -> list[str]:
    """Reasons this config is unsafe to run (empty when it is fine)."""
    problems: list[str] = []
    limits = SafetyLimits(cfg)
    ws = limits.workspace
    for name, b in (("bins.pick", cfg.bins.pick), ("bins.place", cfg.bins.place)):
        if any(abs(a) > 1e-9 for a in b.pose.rpy):
            problems.append(f"{name}.pose.rpy: bins must be axis-aligned (rpy 0), got {b.pose.rpy}")
        box = bin_box(b)
        if not (ws.contains(box.lo) and ws.contains(box.hi)):
            problems.append(f"{name}: bin volume {box.lo.tolist()}..{box.hi.tolist()} leaves the workspace")
    if limits.travel_z > ws.hi[2]:
        problems.append(f"safety.clearance: travel height {limits.travel_z:.3f} m is above the workspace top {ws.hi[2]}")
    if cfg.policy.descent_speed > cfg.safety.max_descent_speed:
        problems.append(f"policy.descent_speed: {cfg.policy.descent_speed} exceeds safety.max_descent_speed "
                        f"{cfg.safety.max_descent_speed}")
    if cfg.policy.force_threshold > cfg.safety.max_force:
        problems.append(f"policy.force_threshold: {cfg.policy.force_threshold} N exceeds safety.max_force")
    pick, place = bin_box(cfg.bins.pick), bin_box(cfg.bins.place)
    if np.all(pick.lo[:2] < place.hi[:2]) and np.all(place.lo[:2] < pick.hi[:2]):
        problems.append("bins: the pick and place bins overlap")
    cam = np.asarray(cfg.camera.T_base_cam.xyz, float)
    if ws.contains(cam):
        problems.append(f"camera.T_base_cam: the camera at {cam.tolist()} is inside the workspace (the arm could hit it)")
    if robot is not None:
        home = robot.fk(np.asarray(cfg.arm.home_q, float))[:3, 3]
        if not ws.contains(home):
            problems.append(f"arm.home_q: the home pose puts the tooltip at {np.round(home, 3).tolist()}, outside the workspace")
    return problems
