"""The emulated arm's body: UR kinematics from `kinematics`, the joint state, the suction cup's contact
with the world (compression, force, seal) and the vacuum it pulls.

Contact model (the tool points down): the cup's rim is the TCP; pressing it `c` metres into a surface
compresses the cup with a soft spring up to `compression`, then the item (or floor) pushes back stiffly.
A seal forms when the valve is open and the rim sits on a sealable patch, pressed at least half the
cup's compression; vacuum then rises with a first-order lag to 1 - leak, reaching the seal threshold
`vacuum_rise_s` after the seal on a leak-free surface (ejector, hose and switch: 50-300 ms in real cells,
150 ms by default, so at descent speeds the cup usually bottoms out before the switch trips), and decays
when it is lost (much faster while a blow-off valve blows air into the cup).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from kinematics import load_robot
from sim_drivers.ur_emulator.contact import FlatWorld, Surface
from sim_drivers.ur_emulator.motion import Motion, ik_or_fail

K_SOFT = 1250.0  # N/m: the cup's bellows (5 N at 4 mm)
K_HARD = 20000.0  # N/m: what the cup pushes on once it is fully compressed
VACUUM_TAU = 0.015  # s: time constant of the vacuum leaking away once the valve closes or the seal is lost
BLOWOFF_SPEEDUP = 5.0  # a blow-off valve pushing air into the cup empties it this many times faster
VACUUM_RISE_S = 0.15  # s: seal to switch on a leak-free surface (the emulator's default)
HISTORY = 2000  # joint positions kept (ticks) for get_actual_joint_positions_history


class EmulatedArm:
    def __init__(self, model: str = "ur5e", calibration=None, q0=(2.8409, -1.6955, 1.9129, -1.7882, -1.5708, -1.8715),
                 world=None, cup_radius: float = 0.017, compression: float = 0.004,
                 vacuum_rise_s: float = VACUUM_RISE_S):
        self.model, self.calibration = model, calibration
        self.vacuum_rise_s = float(vacuum_rise_s)
        self.blowing = False  # the blow-off valve is open
        self.world = world if world is not None else FlatWorld()
        self.cup_radius, self.compression = float(cup_radius), float(compression)
        self.set_tcp([0.0] * 6)
        self.q = np.asarray(q0, float).copy()
        self.qd = np.zeros(6)
        self.motion: Motion | None = None
        self.tick = 0
        self._history: deque[np.ndarray] = deque(maxlen=HISTORY)
        self._history.append(self.q.copy())
        self.surface = Surface(-np.inf)
        self.force = np.zeros(6)
        self.ft_offset = np.zeros(6)
        self.vacuum = 0.0
        self.valve = False
        self.contact_since: int | None = None  # tick at which the cup first touched, while it touches
        self.hold_press = 0.0  # cup compression when it sealed on the item it now holds
        self.update_contact()

    # ------------------------------------------------------------------------------ kinematics
    def set_tcp(self, pose) -> None:
        """The controller's TCP as UR gives it: [x, y, z, rx, ry, rz] in the flange frame."""
        self.tcp_offset = [float(v) for v in pose]
        self.robot = load_robot(self.model, tool_offset=self.tcp_offset, calibration=self.calibration)

    def fk(self, q) -> np.ndarray:
        return self.robot.fk(np.asarray(q, float))

    def tcp(self) -> np.ndarray:
        return self.robot.fk(self.q)

    def ik(self, T: np.ndarray, seed=None) -> np.ndarray:
        return ik_or_fail(self.robot, T, self.q if seed is None else np.asarray(seed, float))

    def set_q(self, q, dt: float) -> None:
        q = np.asarray(q, float)
        self.qd = (q - self.q) / dt if dt > 0 else np.zeros(6)
        self.q = q.copy()

    def tool_velocity(self) -> np.ndarray:
        return self.robot.jacobian(self.q) @ self.qd

    def move_tool(self, v: np.ndarray, dt: float) -> None:
        """Integrate a tool twist (base frame) through the damped pseudo-inverse of the Jacobian."""
        J = self.robot.jacobian(self.q)
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), v * dt)
        self.set_q(self.q + dq, dt)

    def history(self, steps: int) -> np.ndarray:
        steps = int(np.clip(steps, 0, len(self._history) - 1))
        return self._history[-1 - steps].copy()

    def contact_steps(self) -> int:
        """tool_contact(): ticks since the cup first touched (0 while it touches nothing)."""
        return 0 if self.contact_since is None else max(self.tick - self.contact_since, 1)

    # ---------------------------------------------------------------------------------- contact
    def update_contact(self) -> None:
        T = self.tcp()
        x, y, z = T[:3, 3]
        if self.world.carried() is not None:
            # The cup holds an item: it stays compressed while the item still rests on something, and
            # extends as the arm lifts until the item hangs free (gap > hold_press).
            self.surface = Surface(z + self.hold_press, self.world.carried(), True)
            c = self.hold_press - self.world.carried_gap()
        else:
            self.surface = self.world.surface(x, y, self.cup_radius)
            c = self.surface.z - z
            if c > 0 and self.contact_since is None:  # landed: the world decides now whether it can seal
                self.surface = self.world.begin_touch(x, y, self.surface)
        if c > 0:
            f = K_SOFT * min(c, self.compression) + K_HARD * max(c - self.compression, 0.0)
            if self.contact_since is None:
                self.contact_since = self.tick
        else:
            if self.contact_since is not None:
                self.world.end_touch()
            f, self.contact_since = 0.0, None
        self.press = max(c, 0.0)
        self.force = np.array([0.0, 0.0, f, 0.0, 0.0, 0.0])

    def sealing(self) -> bool:
        held = self.world.carried() is not None
        on_patch = self.surface.sealable and self.press >= 0.5 * self.compression
        return self.valve and (held or on_patch)

    def rise_tau(self, seal_threshold: float) -> float:
        """The first-order time constant that takes a leak-free seal (target 1) to the threshold in the rise time."""
        return max(self.vacuum_rise_s, 1e-6) / np.log(1.0 / (1.0 - min(seal_threshold, 0.999)))

    def update_vacuum(self, dt: float, seal_threshold: float) -> None:
        leak = self.surface.leak if self.world.carried() is None else 0.0
        sealing = self.sealing()
        target = (1.0 - leak) if sealing else 0.0
        if sealing and target > self.vacuum:
            tau = self.rise_tau(seal_threshold)
        else:
            tau = VACUUM_TAU / (BLOWOFF_SPEEDUP if self.blowing and not self.valve else 1.0)
        self.vacuum += (target - self.vacuum) * (1.0 - np.exp(-dt / tau))
        T = self.tcp()
        carried = self.world.carried()
        if carried is None and self.vacuum >= seal_threshold and self.surface.item is not None and self.sealing():
            self.world.attach(self.surface.item, T)
            self.hold_press = self.press
        elif carried is not None and self.vacuum < seal_threshold:
            self.world.release()
        self.world.carry(T)
        if self.world.carried() is not None and not self.world.holds(self.vacuum):
            self.world.release()  # too heavy for the vacuum: it falls off as the arm lifts
            self.vacuum *= 0.5

    def step(self, dt: float, seal_threshold: float) -> None:
        """Advance one controller tick: the motion (if any), then contact and vacuum."""
        self.tick += 1
        done = False
        if self.motion is not None:
            done = self.motion.step(self, dt)
        else:
            self.qd = np.zeros(6)
        if done:
            self.motion = None
        self._history.append(self.q.copy())
        self.update_contact()
        self.update_vacuum(dt, seal_threshold)

    def halt(self) -> None:
        self.motion, self.qd = None, np.zeros(6)

    def relax(self, force_limit: float) -> None:
        """After a collision stop the arm's compliance lets it spring back until the force is bearable."""
        for _ in range(50):
            if self.force[2] <= 0.5 * force_limit:
                return
            T = self.tcp()
            T[2, 3] += 0.0005
            try:
                self.q = self.ik(T)
            except RuntimeError:
                return
            self.update_contact()
