"""Motion generators of the emulated controller: what movej, movel, speedl, stopl, ... do to the joints.

Each motion is stepped with the controller's time step and returns True when it has finished. Joint
moves follow a trapezoidal speed profile in joint space, linear moves one along the tool's straight
line (position by IK each step, seeded with the current joints, as the real controller tracks a line),
speed modes integrate a tool or joint velocity that ramps towards its target at the given acceleration.

The speed slider times every motion, as the controller's trajectory generator does: `arm.speed_scale`
(slider x speed scaling, set by the controller each tick) is the fraction of real time a move's profile
advances by, so a move at 30 % takes 1/0.3 as long and a slider at 0 holds the arm where it is. Stops
(stopl, stopj, a stopped program) are never slowed down by it.
"""

from __future__ import annotations

import numpy as np

from kinematics import IKError, matrix_to_rotvec, rotvec_to_matrix

# rad/s^2 of the leading joint when a program stops or pauses mid-motion (the watchdog, the pendant). UR does not
# publish it; a halted program stops "very sudden[ly]" (Universal_Robots_Client_Library PR #490: without a stopj
# first), so a real arm brakes at least this hard; a test's bound that holds here holds there.
PROGRAM_STOP_DECELERATION = 10.0

ROT_RADIUS = 0.1  # m: a rotation of 1 rad counts as this much tool travel when a move only turns


def _scale(arm) -> float:
    return float(getattr(arm, "speed_scale", 1.0))


class MotionError(RuntimeError):
    """The controller cannot follow the motion (no IK solution): the program stops, as on a real UR."""


class Trapezoid:
    """Distance s(t) over [0, L] with speed limit v and acceleration a (triangular when L is short)."""

    def __init__(self, length: float, v: float, a: float):
        self.L, self.v, self.a = float(length), max(float(v), 1e-9), max(float(a), 1e-9)
        if self.L * self.a < self.v ** 2:  # never reaches full speed
            self.v = np.sqrt(self.L * self.a)
        self.ta = self.v / self.a
        self.T = (2 * self.ta + (self.L - self.v * self.ta) / self.v) if self.L > 0 else 0.0

    def s(self, t: float) -> float:
        if t >= self.T:
            return self.L
        if t < self.ta:
            return 0.5 * self.a * t * t
        if t > self.T - self.ta:
            r = self.T - t
            return self.L - 0.5 * self.a * r * r
        return 0.5 * self.a * self.ta ** 2 + self.v * (t - self.ta)


class Motion:
    name = "motion"

    def step(self, arm, dt: float) -> bool:  # pragma: no cover - interface
        raise NotImplementedError


class JointMove(Motion):
    name = "movej"

    def __init__(self, q0: np.ndarray, q1: np.ndarray, v: float, a: float):
        self.q0, self.dq = np.asarray(q0, float), np.asarray(q1, float) - np.asarray(q0, float)
        L = float(np.max(np.abs(self.dq)))
        self.prof, self.t = Trapezoid(L, v, a), 0.0
        self.L = L

    def step(self, arm, dt: float) -> bool:
        self.t += dt * _scale(arm)
        u = self.prof.s(self.t) / self.L if self.L > 0 else 1.0
        arm.set_q(self.q0 + u * self.dq, dt)
        return self.t >= self.prof.T


class LinearMove(Motion):
    name = "movel"

    def __init__(self, T0: np.ndarray, T1: np.ndarray, v: float, a: float):
        self.p0, self.dp = T0[:3, 3].copy(), T1[:3, 3] - T0[:3, 3]
        self.R0 = T0[:3, :3].copy()
        self.w = matrix_to_rotvec(self.R0.T @ T1[:3, :3])  # rotation in the start tool frame
        L = max(float(np.linalg.norm(self.dp)), float(np.linalg.norm(self.w)) * ROT_RADIUS)
        self.prof, self.t, self.L = Trapezoid(L, v, a), 0.0, L

    def pose(self, u: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R0 @ rotvec_to_matrix(u * self.w)
        T[:3, 3] = self.p0 + u * self.dp
        return T

    def step(self, arm, dt: float) -> bool:
        self.t += dt * _scale(arm)
        u = self.prof.s(self.t) / self.L if self.L > 0 else 1.0
        arm.set_q(arm.ik(self.pose(u)), dt)
        return self.t >= self.prof.T


class PathMove(Motion):
    """move_path (ur_rtde's cmd 45: the movels injected into exec_move_path) along drivers.path.BlendedPath: through
    each blended waypoint without stopping, within its radius of it, to a stop at the last. A path the controller
    refuses (blends that overlap or take more than half a segment) is a runtime error before the arm moves."""

    name = "move_path"

    def __init__(self, T0: np.ndarray, waypoints):
        from drivers.path import BlendedPath, PathError

        try:
            self.path = BlendedPath(T0, waypoints, "movel")
        except PathError as exc:
            raise MotionError(str(exc)) from None
        self.t = 0.0

    def step(self, arm, dt: float) -> bool:
        self.t += dt * _scale(arm)
        arm.set_q(arm.ik(self.path.pose_at(self.t)), dt)
        return self.t >= self.path.duration


class SpeedL(Motion):
    """speedl: the tool's velocity [vx, vy, vz, wx, wy, wz] (base frame) ramps to `xd` at `a` and holds."""

    name = "speedl"

    def __init__(self, arm, xd, a: float):
        self.v = arm.tool_velocity()
        self.retarget(xd, a)

    def retarget(self, xd, a: float) -> None:
        self.xd, self.a = np.asarray(xd, float), max(float(a), 1e-6)

    def step(self, arm, dt: float) -> bool:
        k = _scale(arm)  # time scaling: the speed target by k, the ramp by k^2
        dv = self.xd * k - self.v
        n = np.linalg.norm(dv[:3])
        lim = self.a * k * k * dt
        if n > lim:
            dv = dv * (lim / n)
        self.v = self.v + dv
        arm.move_tool(self.v, dt)
        return False


class SpeedJ(Motion):
    name = "speedj"

    def __init__(self, arm, qd, a: float):
        self.qd = arm.qd.copy()
        self.retarget(qd, a)

    def retarget(self, qd, a: float) -> None:
        self.target, self.a = np.asarray(qd, float), max(float(a), 1e-6)

    def step(self, arm, dt: float) -> bool:
        k = _scale(arm)
        lim = self.a * k * k * dt
        self.qd += np.clip(self.target * k - self.qd, -lim, lim)
        arm.set_q(arm.q + self.qd * dt, dt)
        return False


class StopL(Motion):
    """stopl(a): the tool decelerates along its current direction at `a` m/s^2."""

    name = "stopl"

    def __init__(self, arm, a: float):
        self.v, self.a = arm.tool_velocity(), max(float(a), 1e-6)

    def step(self, arm, dt: float) -> bool:
        n = float(np.linalg.norm(self.v[:3]))
        scale = max(n - self.a * dt, 0.0) / n if n > 1e-12 else 0.0
        self.v = self.v * scale
        arm.move_tool(self.v, dt)
        return scale == 0.0


class StopJ(Motion):
    """stopj(a): the joints decelerate together, the leading axis at `a` rad/s^2 (URScript), so the joint
    velocity keeps its direction and the tool stays close to the path it was on."""

    name = "stopj"

    def __init__(self, arm, a: float):
        self.qd, self.a = arm.qd.copy(), max(float(a), 1e-6)

    def step(self, arm, dt: float) -> bool:
        lead = float(np.max(np.abs(self.qd)))
        scale = max(lead - self.a * dt, 0.0) / lead if lead > 1e-12 else 0.0
        self.qd = self.qd * scale
        arm.set_q(arm.q + self.qd * dt, dt)
        return scale == 0.0


class UntilContact(Motion):
    """move_until_contact: speedl until tool_contact() fires, then stopl(3) and movel back to the joints
    at the onset of contact (as ur_rtde's control script does)."""

    name = "move_until_contact"

    def __init__(self, arm, xd, a: float):
        self.speed, self.phase = SpeedL(arm, xd, a), None

    def step(self, arm, dt: float) -> bool:
        if self.phase is None:
            self.speed.step(arm, dt)
            back = arm.contact_steps()
            if back > 0:
                self.q_contact = arm.history(back)
                self.phase = [StopL(arm, 3.0)]
            return False
        if self.phase[0].step(arm, dt):
            done = self.phase.pop(0)
            if isinstance(done, StopL):
                self.phase.append(LinearMove(arm.tcp(), arm.fk(self.q_contact), 0.25, 1.2))
        return not self.phase


def ik_or_fail(robot, T: np.ndarray, seed: np.ndarray) -> np.ndarray:
    try:
        return robot.ik(T, seed, tol=1e-7, max_iter=50)
    except IKError as exc:
        raise MotionError(f"inverse kinematics failed for the target pose ({exc})") from None
