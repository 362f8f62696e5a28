"""What the bring-up commands share (`cell calibrate tcp` and `hand-eye`, `cell teach bins`, `cell jog`, `cell
poke`; `cell gripper check` uses its moves): the cell's drivers opened for a person at the terminal with every
motion through `SafeArm`, the guarded touch that finds the surface under the cup, the moves they share (rise
to travel height, home, the camera-clear pose, a frame taken once the arm stands still), and the fits of what
the touches found (a floor plane, a bin's rectangle).

A touch is the pick loop's descent without the vacuum: straight down at `descent.speed` until
`descent.force_threshold`, as deep as the safety rules allow at that place; the contact height is the FK of
the joints at the stop (robot.tool_offset's tooltip, like every label), so a touch sees what a label sees.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from cell.config import Config
from cell.errors import UserError
from cell.frame_capture import wait_until_still
from cell.preflight import check_config
from cell.safety import FLOOR_SLACK, TOOL_DOWN, Box, SafeArm, SafetyLimits
from drivers.base import CameraTimeout, ContactResult, DriverError, Frame, SafetyViolation, StopReason

BRINGUP_SPEED = 0.25  # m/s of Cartesian moves while a person stands by the arm (at most safety.max_speed)
APPROACH_ABOVE_RIM = 0.02  # m over the highest rim where a touch's guarded descent starts
DEPTH_EPS = 1e-6  # m kept above the deepest point the rules allow (the check compares floats)


def fmt(v, digits: int = 4) -> str:
    return "[" + ", ".join(f"{x:+.{digits}f}" for x in np.asarray(v, float).ravel()) + "]"


def tool_down(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = TOOL_DOWN, (x, y, z)
    return T


def rise_to_travel(arm: SafeArm, speed: float, accel: float) -> None:
    """Straight up to travel height keeping the tool's orientation (out of a bin before anything else);
    nothing when the tool is there or higher."""
    T = arm.tcp_pose().copy()
    if T[2, 3] < arm.limits.travel_z - 1e-4:
        T[2, 3] = arm.limits.travel_z
        arm.move_to(T, speed, accel)


def go_home(arm: SafeArm, home_q, speed: float, joint_speed: float, accel: float) -> None:
    """Up out of a bin (`rise_to_travel`), then a joint move to arm.home_q: a known configuration (IK branch, wrist
    turns) for the Cartesian moves that follow, as a UR program's first moveJ. A joint move straight from
    inside a bin could sweep the tool through a wall (SafeArm refuses such a path)."""
    rise_to_travel(arm, speed, accel)
    q = np.asarray(home_q, float)
    arm.move_joints(q, arm.joint_move_speed(q, joint_speed), arm.limits.s.max_joint_acceleration)


@dataclass
class Session:
    """The cell's drivers, open, and the guard every motion goes through."""

    cfg: Config
    hw: object  # cell.hardware.Hardware
    robot: object  # kinematics.RobotModel
    limits: SafetyLimits
    arm: SafeArm
    sleep: Callable[[float], None] = time.sleep

    @classmethod
    def of(cls, cfg: Config, hw, robot) -> Session:
        """A session on `hw` (connected by the caller), its arm behind a SafeArm with `cfg`'s limits."""
        limits = SafetyLimits(cfg)
        return cls(cfg, hw, robot, limits, SafeArm(hw.arm, limits, robot))

    @property
    def speed(self) -> float:
        return min(BRINGUP_SPEED, self.cfg.safety.max_speed)

    @property
    def accel(self) -> float:
        return self.cfg.safety.max_acceleration

    @property
    def joint_speed(self) -> float:
        return self.cfg.safety.max_joint_speed

    @property
    def approach_z(self) -> float:
        return min(self.limits.rim_z + APPROACH_ABOVE_RIM, self.limits.travel_z)

    def tcp(self) -> np.ndarray:
        return self.arm.tcp_pose()

    def move_joints(self, q) -> None:
        """A joint move at safety.max_joint_speed (slower where the tool would pass safety.max_speed)."""
        q = np.asarray(q, float)
        self.arm.move_joints(q, self.arm.joint_move_speed(q, self.joint_speed), self.limits.s.max_joint_acceleration)

    def rise(self) -> None:
        rise_to_travel(self.arm, self.speed, self.accel)

    def home(self) -> None:
        go_home(self.arm, self.cfg.arm.home_q, self.speed, self.joint_speed, self.accel)

    def start(self) -> None:
        """The first motion of a run of automatic touches, as the pick loop's (`go_home`)."""
        self.home()

    def go_clear(self) -> None:
        """To the camera-clear pose (arm.camera_clear; home without one): out of the camera's view."""
        clear = self.cfg.arm.camera_clear
        if clear is None:
            self.home()
            return
        self.rise()
        if clear.q is not None:
            self.move_joints(clear.q)
        else:
            self.arm.move_to(clear.pose.matrix(), self.speed, self.accel)

    def frame(self) -> Frame:
        """A frame exposed after the arm stopped: once the joints stand still, the first frame stamped later
        than the camera's clock at that moment (as the pick loop's capture takes it)."""
        wait_until_still(self.arm, self.sleep)
        t_stop = self.hw.camera.clock()
        c = self.cfg.camera
        for _ in range(c.fps + 1):
            for attempt in range(c.retries + 1):
                try:
                    f = self.hw.camera.read(timeout=c.timeout_s)
                    break
                except CameraTimeout:
                    if attempt == c.retries:
                        raise UserError(f"camera gave no frame in {c.retries + 1} tries of {c.timeout_s} s") from None
                    self.sleep(min(0.1 * 2 ** attempt, 5.0))
            if t_stop is None or f.timestamp > t_stop:
                return f
        raise UserError("camera: no frame stamped after the arm stopped (its timestamps are not on its clock())")

    def deepest_at(self, x: float, y: float) -> float:
        """The lowest tooltip height the rules allow over (x, y): just under a bin's floor inside its walls
        (with the cup's radius to spare), the workspace floor at most."""
        ws_floor = float(self.limits.workspace.lo[2])
        for b in self.limits.bins.values():
            if b.inside_xy(np.array([[x, y]]), self.limits.cup_radius)[0]:
                return max(ws_floor, float(b.lo[2]) - FLOOR_SLACK) + DEPTH_EPS
        raise UserError(f"({x:.4f}, {y:.4f}) m is not inside a bin with the cup's radius to spare from its walls: only "
                        "there may the cup go below the rims (bins.*.pose, bins.*.size)")

    def go_above(self, x: float, y: float, z: float) -> None:
        """Tool down over (x, y) at height z: up first if the tool is lower, then across."""
        T = self.arm.tcp_pose()
        if T[2, 3] < z - 1e-4:
            self.arm.move_to(tool_down(T[0, 3], T[1, 3], z), self.speed, self.accel)
        self.arm.move_to(tool_down(x, y, z), self.speed, self.accel)

    def touch(self, x: float, y: float) -> ContactResult:
        """A guarded poke with the vacuum off at (x, y): from just over the rims straight down until the
        force threshold (or as deep as the rules allow), then back up to where it started."""
        p = self.cfg.descent
        z0 = self.approach_z
        self.go_above(x, y, z0)
        result = self.arm.descend_until_contact(p.speed, z0 - self.deepest_at(x, y), p.force_threshold, None)
        self.arm.move_to(tool_down(x, y, z0), self.speed, self.accel)
        return result

    def contact(self, result: ContactResult) -> np.ndarray:
        """The tooltip at the stop by FK of the joints there (what a label's z is)."""
        return self.robot.tooltip_position(result.q)


@contextlib.contextmanager
def open_session(cfg: Config, what: str, camera: bool = False) -> Iterator[Session]:
    """The drivers `cfg` names, connected (the camera only with `camera`), after `check_config` passed; a
    driver's error or a refused motion becomes one line for the person at the terminal."""
    from cell.hardware import build_hardware
    from kinematics import build_robot

    robot = build_robot(cfg.robot)
    problems = check_config(cfg, robot)
    if problems:
        raise UserError(f"{what}: unsafe configuration, refusing to move: " + "; ".join(problems), status=2)
    hw = build_hardware(cfg, robot, check_view=False)  # bring-up is where a camera pose that misses a bin is put right
    try:
        for dev in (hw.arm, hw.gripper, *([hw.camera] if camera else [])):
            dev.connect()
        hw.gripper.vacuum_off()  # a touch is a force stop: a cup left sucking would seal instead
        yield Session.of(cfg, hw, robot)
    except SafetyViolation as exc:
        raise UserError(f"{what} refused: {exc}") from None
    except DriverError as exc:
        raise UserError(f"{what}: {exc}") from None
    finally:
        hw.close()


# ------------------------------------------------------------------------------------------- fits
@dataclass(frozen=True)
class PlaneFit:
    """z = height + slope . (xy - centre) through touched points, with the tool's z error when solved for."""

    height: float  # m at `centre`
    slope: np.ndarray  # dz/dx, dz/dy
    centre: np.ndarray  # (x, y) the height is given at
    residuals: np.ndarray  # m, one per point
    tool_dz: float = 0.0  # m the tool is longer than configured (solve_tool), else 0

    @property
    def tilt_deg(self) -> float:
        return float(np.degrees(np.arctan(np.hypot(*self.slope))))

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals ** 2)))


def fit_plane(points: np.ndarray, centre: np.ndarray, tool_axes: np.ndarray | None = None,
              floor_z: float | None = None) -> PlaneFit:
    """Least squares over touched tooltip points (N, 3). With `floor_z` (the surface's known height at
    `centre`) and `tool_axes` (the tool's z axis in base at each touch, (N, 3)), it also solves for how much
    longer the tool is than the FK's: each true contact is point + dz * axis."""
    pts = np.asarray(points, float)
    d = pts[:, :2] - np.asarray(centre, float)[:2]
    if floor_z is None:
        A, b = np.column_stack([np.ones(len(pts)), d]), pts[:, 2]
    else:
        A, b = np.column_stack([-np.asarray(tool_axes, float)[:, 2], d]), pts[:, 2] - floor_z
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    res = b - A @ coef
    if floor_z is None:
        return PlaneFit(float(coef[0]), coef[1:], np.asarray(centre, float)[:2], res)
    return PlaneFit(float(floor_z), coef[1:], np.asarray(centre, float)[:2], res, tool_dz=float(coef[0]))


@dataclass(frozen=True)
class RectFit:
    """A rectangle in the base xy plane: centre, yaw (rad, of its local x axis) and half sizes (m)."""

    centre: np.ndarray
    yaw: float
    half: np.ndarray
    residuals: np.ndarray  # m, each point's distance from its side

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals ** 2)))


def fit_rectangle(points: np.ndarray, sides: list[tuple[int, int]], guess: Box) -> RectFit:
    """The rectangle whose sides the points (N, 2) lie on: `sides[i]` = (axis, sign) names point i's side in
    the rectangle's own frame (axis 0: the side with local x = sign * half x). A corner lies on two sides:
    give it twice. `guess` (the configured bin) starts the solve and fixes which side is which."""
    pts = np.asarray(points, float)[:, :2]
    axis = np.array([a for a, _ in sides])
    sign = np.array([s for _, s in sides], float)
    if not all(np.any((axis == a) & (sign == s)) for a in (0, 1) for s in (-1, 1)):
        raise ValueError("fit_rectangle needs points on all four sides")

    def residuals(x: np.ndarray) -> np.ndarray:
        c, s = np.cos(x[2]), np.sin(x[2])
        d = pts - x[:2]
        local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
        return sign * local[np.arange(len(pts)), axis] - x[3 + axis]

    x0 = np.r_[guess.centre[:2], guess.yaw, guess.half_xy]
    sol = least_squares(residuals, x0, x_scale=[0.1, 0.1, 0.1, 0.1, 0.1])
    yaw = float(np.arctan2(np.sin(sol.x[2]), np.cos(sol.x[2])))
    return RectFit(sol.x[:2].copy(), yaw, sol.x[3:].copy(), residuals(sol.x))


def stopped_on_surface(result: ContactResult) -> bool:
    """A touch that ended on the force (or a seal), not at the travel limit or its timeout."""
    return result.reason in (StopReason.FORCE, StopReason.VACUUM_SEAL)
