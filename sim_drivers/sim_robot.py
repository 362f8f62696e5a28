"""The simulated UR arm and suction gripper, acting on the bin world.

The arm is kinematic: a move checks the safety limits and reachability (IK within joint limits), then
teleports and lets simulated time pass (distance / speed plus the ramps). A descent ray-casts the cup's footprint (a disc
under the tooltip) to find where it first touches, stops after the compliant cup has compressed, and
reports joint angles from IK of that true contact pose plus encoder noise. Whether the cup seals depends
on the surface under it; a sealed item rides along with the tool until the vacuum is switched off. The
vacuum takes `sim.vacuum_rise_s` to reach the switch's threshold after the seal (ejector, hose and switch),
so at descent speeds the cup usually bottoms out first and the seal shows during the loop's seal wait.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.base import Arm, ContactResult, DriverError, Gripper, ProtectiveStop, SafetyViolation, StopReason
from drivers.path import BlendedPath, PathError
from kinematics import IKError, RobotModel
from kinematics.transforms import matrix_to_rotvec, rotvec_to_matrix
from sim_drivers.config import SimArmSection, SimGripperSection, SimSection
from sim_drivers.world import SCENE, BinWorld

G = 9.81
WATCH_STEPS = 20  # steps of a watched move (move_to_while): 2 cm apart on a 0.4 m carry
SEALED_LEVEL = 0.9  # the vacuum a leak-free seal settles at (of the generator's full vacuum)
# m/s^2 a descent ramps up to its speed at (and down again at its travel limit), as drivers.ur's descent moveL
# does: negligible at probing speeds (25 ms at 0.05 m/s), a quarter of a second at a fast approach's 0.25 m/s.
DESCENT_ACCELERATION = 1.0
# A descent stopped by force goes on after the threshold for one control cycle and then brakes (drivers.ur: a stopJ
# at 30 rad/s^2, the wrist leading at ~3 rad/s per m/s of tool speed), pressing into what it met with the stiffness
# of the fully compressed cup (the UR emulator's K_HARD). Past the arm's own force limit the real controller
# protective-stops: ~20 N at probing speeds, ~90 N at a fast approach's 0.25 m/s, ~280 N (a stop) at 0.5 m/s.
REACTION_S = 0.002  # one RTDE cycle at 500 Hz
BRAKING_S2_PER_M = 3.0 / (2 * 30.0)  # braking distance = this * speed^2
K_PRESSED = 20000.0  # N/m
K_BELLOWS = 1250.0  # N/m: the cup's bellows before it is fully compressed (the UR emulator's K_SOFT: 5 N at 4 mm)


def peak_force(threshold: float, speed: float) -> float:
    """The TCP force at the end of a descent that the force stopped at `threshold` (N), moving at `speed` (m/s)."""
    return float(threshold + K_PRESSED * (speed * REACTION_S + BRAKING_S2_PER_M * speed * speed))


def pressed(force: float, compression: float) -> float:
    """How far (m) the cup is pressed into a surface when it pushes back with `force` (N): the bellows, and once
    fully compressed whatever force it takes (what it pushes on is stiff: the braking past it is peak_force's)."""
    return min(force / K_BELLOWS, compression)


def pushes(press: float, compression: float) -> float:
    """The force (N) of the cup's bellows pressed `press` metres, short of fully compressed."""
    return K_BELLOWS * min(press, compression)


def descent_time(distance: float, speed: float, to_rest: bool, acceleration: float = DESCENT_ACCELERATION) -> float:
    """Seconds a descent from rest takes to cover `distance` at `speed`: the ramp up at `acceleration`, and with
    `to_rest` the ramp down to a standstill at the end (a travel limit); a contact stops it where it is."""
    d, v, a = max(float(distance), 0.0), float(speed), float(acceleration)
    if to_rest:
        return 2.0 * float(np.sqrt(d / a)) if d * a < v * v else d / v + v / a
    return float(np.sqrt(2.0 * d / a)) if 2.0 * d * a < v * v else d / v + v / (2.0 * a)


def disc_samples(radius: float, rings: int = 3) -> np.ndarray:
    """Points (N, 2) covering a disc: the centre and `rings` rings of 6, 12, 18... points."""
    pts = [np.zeros(2)]
    for k in range(1, rings + 1):
        a = np.arange(6 * k) * 2 * np.pi / (6 * k) + (k % 2) * np.pi / (6 * k)
        pts.extend(radius * k / rings * np.column_stack([np.cos(a), np.sin(a)]))
    return np.array(pts)


@dataclass
class Touch:
    """The cup resting on a surface: what it touches, and the odds of a seal there."""

    item: int  # item index, -1 for a bin or the table
    seal_prob: float
    leak: float  # porosity of the surface: vacuum lost through it
    T_base_tool: np.ndarray = field(repr=False)


class SimGripper(Gripper):
    """Vacuum suction cup. The vacuum level is 0..1 of the generator's full vacuum; `has_seal` when it
    reaches gripper.seal_threshold. The generator's vacuum and the hold margin are the world's (`sim:`)."""

    def __init__(self, world: BinWorld, gripper: SimGripperSection, sim: SimSection, rng: np.random.Generator):
        self.world, self.rng = world, rng
        self.diameter = gripper.cup_diameter
        self.compression = gripper.compression
        self.seal_threshold = gripper.seal_threshold
        self.rise_s = sim.vacuum_rise_s
        self.seal_since: float | None = None  # world time the vacuum began to build on the seal
        self.stuck_high = False  # fault injection: the vacuum switch reads a seal whatever the vacuum
        self.vacuum_kpa = sim.vacuum_kpa
        self.safety_factor = sim.lift_safety_factor
        self.on = False
        self.level = 0.0  # current vacuum level
        self.touch: Touch | None = None  # set by the arm while the cup rests on a surface
        self.sealed_on: int | None = None  # item index (-1: a static surface) the cup is sealed to
        self.contact_force = 0.0
        self.dropped: list[str] = []  # items too heavy for the cup, lost on the way up

    def connect(self) -> None:
        """Nothing to open: the simulated world lives in this process."""

    def close(self) -> None:
        self.vacuum_off()

    def clock(self) -> float:
        """Now, on the clock the vacuum's timing runs on: the world's simulated time (motions and wait_seal
        let it pass), so that `cell gripper check` can time the rise and release as it would on a real tool."""
        return self.world.time

    # --- the physics of sealing
    def _tau(self) -> float:
        """Time constant of the vacuum building on a seal: a leak-free seal reaches the threshold in rise_s."""
        thr = min(self.seal_threshold, 0.99 * SEALED_LEVEL)
        return max(self.rise_s, 1e-9) / np.log(SEALED_LEVEL / (SEALED_LEVEL - thr))

    def trip_delay(self) -> float:
        """From the seal to the switch tripping on it (inf for a seal too leaky ever to trip it)."""
        if self.seal_since is None or self.level < self.seal_threshold:
            return np.inf
        if self.rise_s <= 0:
            return 0.0
        return float(self._tau() * np.log(self.level / (self.level - self.seal_threshold + 1e-12)))

    def try_seal(self, t_touch: float | None = None) -> bool:
        """The vacuum is on and the cup rests on a surface (since world time `t_touch`): does it seal? A seal
        holds the item at once, but its vacuum builds over the rise time (`vacuum_level`)."""
        t = self.touch
        if not self.on or t is None or self.sealed_on is not None:
            return self.sealed_on is not None
        if self.rng.random() < t.seal_prob:
            # Air drawn through a porous skin varies from spot to spot (folds, seams, print).
            leak = t.leak * self.rng.uniform(0.5, 1.5)
            self.level = float(np.clip(0.9 * (1.0 - leak) + 0.02 * self.rng.standard_normal(), 0.0, 1.0))
        else:  # leaking: some vacuum builds but not enough
            self.level = float(np.clip(0.15 + 0.3 * t.seal_prob * self.rng.random(), 0.0, 1.0))
        if self.level < self.seal_threshold:
            return False
        self.seal_since = self.world.time if t_touch is None else float(t_touch)
        self.sealed_on = t.item
        if t.item >= 0:
            self.world.attach(t.item, t.T_base_tool)
        return True

    def hold_force(self) -> float:
        """What the cup can hold at the current vacuum (N): pressure difference times the cup's area."""
        return self.vacuum_level() * self.vacuum_kpa * 1e3 * np.pi * (self.diameter / 2) ** 2

    def on_lift(self) -> None:
        """The tool leaves the surface it rests on: a seal on a bin lets go, a heavy item drops off."""
        self.touch = None
        self.contact_force = 0.0
        if self.sealed_on is None:
            if self.on:
                self.level = 0.02
            return
        if self.sealed_on < 0:  # sealed on a bin floor or wall: nothing comes along
            self._unseal()
            return
        it = self.world.items[self.sealed_on]
        if it.mass * G * self.safety_factor > self.hold_force():
            self.dropped.append(it.name)
            self._unseal()

    def _unseal(self) -> None:
        if self.sealed_on is not None and self.sealed_on >= 0:
            self.world.release()
        self.sealed_on, self.seal_since = None, None
        self.level = 0.02 if self.on else 0.0

    # --- the Gripper contract
    def vacuum_on(self) -> None:
        self.on = True
        self.level = max(self.level, 0.02)
        self.try_seal()

    def vacuum_off(self) -> None:
        self.on = False
        self._unseal()
        self.level = 0.0

    def has_seal(self) -> bool:
        return self.stuck_high or self.vacuum_level() >= self.seal_threshold

    def vacuum_level(self) -> float:
        if self.seal_since is None or self.rise_s <= 0:
            return float(self.level)
        dt = max(self.world.time - self.seal_since, 0.0)
        return float(self.level * (1.0 - np.exp(-dt / self._tau())))

    def blow_off(self, seconds: float) -> None:
        """The simulated cup lets go the moment its valve closes; the blow-off only takes its time."""
        self.world.advance(max(float(seconds), 0.0))

    def wait_seal(self, timeout: float, sealed: bool = True) -> bool:
        """Let simulated time pass (the arm holding still) until the seal reads `sealed`, at most `timeout`."""
        timeout = max(float(timeout), 0.0)
        if self.has_seal() == sealed:
            return True
        if sealed and self.sealed_on is not None:
            need = self.seal_since + self.trip_delay() - self.world.time
            if need <= timeout:
                self.world.advance(max(need, 0.0) + 1e-6)
                return self.has_seal()
        self.world.advance(timeout)
        return self.has_seal() == sealed

    def force(self) -> float | None:
        return float(self.contact_force)

    def held_mass(self) -> float | None:
        """The simulated cup knows what it holds."""
        if self.sealed_on is None or self.sealed_on < 0:
            return None
        return float(self.world.items[self.sealed_on].mass)


class SimArm(Arm):
    """`safety` is the limits the controller enforces (the cell's `safety:` section: workspace, speeds,
    accelerations, force); `sim` the world's descent and sealing physics."""

    def __init__(self, world: BinWorld, robot: RobotModel, arm: SimArmSection, safety, sim: SimSection,
                 gripper: SimGripper, rng: np.random.Generator):
        self.world, self.robot, self.gripper, self.rng = world, robot, gripper, rng
        self.safety = safety
        self.encoder_noise = arm.encoder_noise_rad
        self.force_limit = arm.force_limit
        self.early_retract = sim.early_retract_fraction
        self.max_tilt = np.radians(sim.max_seal_tilt_deg)
        self.q = np.array(arm.home_q, dtype=float)
        # Where the cup really is, from the TCP that robot.tool_offset names (sim.tool_length: the tool is longer
        # or shorter than configured): the arm moves and reports the configured TCP, the world feels this one.
        true_tool = robot.T_flange_tool.copy()
        if sim.tool_length is not None:
            true_tool[2, 3] = sim.tool_length
        self.T_tcp_cup = np.linalg.inv(robot.T_flange_tool) @ true_tool
        self.disc = disc_samples(gripper.diameter / 2)
        self._stopped = False
        self._stop_pending = False

    def connect(self) -> None:
        """Nothing to open: the simulated world lives in this process."""

    def close(self) -> None:
        """Nothing to release."""

    # --- fault injection
    def inject_protective_stop(self, now: bool = False) -> None:
        """The next motion (or, with `now`, this instant) ends in a protective stop."""
        if now:
            self._stopped = True
        else:
            self._stop_pending = True

    def is_protective_stopped(self) -> bool:
        return self._stopped

    def recover(self) -> None:
        self._stopped = False
        self._stop_pending = False

    def _motion_allowed(self) -> None:
        if self._stop_pending:
            self._stop_pending, self._stopped = False, True
        if self._stopped:
            raise ProtectiveStop("protective stop (injected); call recover() to resume")

    # --- state
    def joint_positions(self) -> np.ndarray:
        return self.q + self.encoder_noise * self.rng.standard_normal(self.q.shape)

    def joint_speeds(self) -> np.ndarray:
        return np.zeros(self.robot.nq)  # kinematic: a move that has returned has ended

    def tcp_pose(self) -> np.ndarray:
        return self.robot.fk(self.q)

    def tcp_force(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.gripper.contact_force, 0.0, 0.0, 0.0])

    # --- motion
    def _check_limits(self, speed: float, acceleration: float, max_speed: float) -> None:
        if not (0 < speed <= max_speed):
            raise SafetyViolation(f"speed {speed} is outside (0, {max_speed}]")
        if not (0 < acceleration <= self.safety.max_acceleration):
            raise SafetyViolation(f"acceleration {acceleration} is outside (0, {self.safety.max_acceleration}]")

    def _check_workspace(self, p: np.ndarray) -> None:
        lo, hi = np.array(self.safety.workspace.min), np.array(self.safety.workspace.max)
        if np.any(p < lo - 1e-9) or np.any(p > hi + 1e-9):
            raise SafetyViolation(f"target {np.round(p, 4).tolist()} leaves the workspace {lo.tolist()}..{hi.tolist()}")

    def _go(self, q: np.ndarray, duration: float) -> None:
        self.q = q
        self.world.advance(duration)
        T = self.robot.fk(q) @ self.T_tcp_cup
        self.world.carry(T)
        if self.gripper.touch is not None:
            self.gripper.on_lift()
        if self.world.pile_disturbed:  # an item was taken off or pushed: the pile slumps
            self.world.pile_disturbed = False
            self.world.settle(max_time=0.5)

    def move_to(self, pose: np.ndarray, speed: float, acceleration: float) -> None:
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError("pose must be a finite 4x4 transform")
        self._check_limits(speed, acceleration, self.safety.max_speed)
        self._check_workspace(pose[:3, 3])  # the box is convex: both ends inside -> the line inside
        self._motion_allowed()
        try:
            q = self.robot.ik(pose, self.q)
        except IKError as exc:
            raise SafetyViolation(f"pose {np.round(pose[:3, 3], 4).tolist()} is unreachable: {exc}") from None
        dist = float(np.linalg.norm(pose[:3, 3] - self.robot.fk(self.q)[:3, 3]))
        self._go(q, dist / speed + speed / acceleration)

    def move_to_while(self, pose: np.ndarray, speed: float, acceleration: float, during) -> None:
        """`move_to` in WATCH_STEPS steps along the straight line, each taking its share of the move's time,
        with `during()` after each. Simulated time that `during` spends (a camera read) is time the arm keeps
        moving in: the next step goes to where the arm is by then, as a real arm does not wait for the host."""
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError("pose must be a finite 4x4 transform")
        self._check_limits(speed, acceleration, self.safety.max_speed)
        self._check_workspace(pose[:3, 3])
        self._motion_allowed()
        T0 = self.robot.fk(self.q)
        duration = float(np.linalg.norm(pose[:3, 3] - T0[:3, 3])) / speed + speed / acceleration
        turn = matrix_to_rotvec(T0[:3, :3].T @ pose[:3, :3])
        t0, done = self.world.time, 0.0
        while done < 1.0:
            done = min(max((self.world.time - t0) / duration, done) + 1.0 / WATCH_STEPS, 1.0)
            T = np.eye(4)
            T[:3, :3] = T0[:3, :3] @ rotvec_to_matrix(done * turn)
            T[:3, 3] = T0[:3, 3] + done * (pose[:3, 3] - T0[:3, 3])
            try:
                q = self.robot.ik(pose if done >= 1.0 else T, self.q)
            except IKError as exc:
                raise SafetyViolation(f"pose {np.round(T[:3, 3], 4).tolist()} is unreachable: {exc}") from None
            self._go(q, max(t0 + done * duration - self.world.time, 0.0))
            during()

    def move_path(self, path, force_threshold: float | None = None, during=None) -> ContactResult | None:
        """The controller's blended path (drivers.path.BlendedPath: a bad blend is refused before anything moves,
        every waypoint's speed and acceleration within the controller's limits, IK along the whole path), in its
        simulated time. A last segment straight down with `force_threshold` is a guarded descent: if a surface under
        the cup stops it before its end, the arm goes to where the straight stretch begins in the path's time to
        there and descends from there (descend_until_contact: the contact's physics, its label). With `during`, the arm
        goes in WATCH_STEPS steps along the path, `during()` after each (as move_to_while)."""
        try:
            bp = BlendedPath(self.robot.fk(self.q), path)
        except PathError as exc:
            raise SafetyViolation(str(exc)) from None
        for i, w in enumerate(path):
            last_down = i == len(path) - 1 and force_threshold is not None
            limit = max(self.safety.max_speed, getattr(self.safety, "max_approach_speed", 0.0)) if last_down \
                else self.safety.max_speed
            try:
                self._check_limits(w.speed, w.acceleration, limit)
            except SafetyViolation as exc:
                raise SafetyViolation(f"move_path: waypoint {i}: {exc}") from None
            self._check_workspace(np.asarray(w.pose)[:3, 3])
        self._motion_allowed()
        q, qs = self.q, []
        for s in np.linspace(0.0, bp.length, max(2, int(np.ceil(bp.length / 0.02)) + 1)):
            T = bp.pose_at_s(s)
            try:
                q = self.robot.ik(T, q)
            except IKError as exc:
                raise SafetyViolation(f"move_path: the path at {np.round(T[:3, 3], 4).tolist()} is unreachable: {exc}") from None
            qs.append((s, q))
        end = np.asarray(path[-1].pose, float)
        T_d = bp.pose_at_s(bp.s_descent)
        vertical = np.linalg.norm(T_d[:2, 3] - end[:2, 3]) < 1e-6 and T_d[2, 3] - end[2, 3] > 1e-4
        meets = force_threshold is not None and vertical and self._meets_above(T_d, end, force_threshold)
        s_end = bp.s_descent if meets else bp.length
        steps = np.linspace(0.0, s_end, WATCH_STEPS + 1)[1:] if during is not None else [s_end]
        t_was = 0.0
        for s in steps:
            near = [sq for sq in qs if sq[0] <= s + 1e-9][-1][1]
            T = end if s >= bp.length else bp.pose_at_s(s)
            t = bp.duration if s >= bp.length else bp.time_at(s)
            self._go(self.robot.ik(T, near), t - t_was)
            t_was = t
            if during is not None:
                during()
        if meets:
            return self.descend_until_contact(path[-1].speed, float(T_d[2, 3] - end[2, 3]), force_threshold, None)
        return None

    def _meets_above(self, T_from: np.ndarray, T_end: np.ndarray, force_threshold: float) -> bool:
        """Would a descent from T_from (the configured TCP) stop on a surface before T_end's height?"""
        tip = (T_from @ self.T_tcp_cup)[:3, 3]
        held = -1 if self.world.held is None else self.world.items[self.world.held[0]].body_id
        z_hit, _, _ = self.world.cast_down(tip[:2] + self.disc, tip[2], SCENE, held)
        if not np.isfinite(z_hit).any():
            return False
        z_end = tip[2] - (T_from[2, 3] - T_end[2, 3])
        return float(np.nanmax(z_hit)) - pressed(force_threshold, self.gripper.compression) >= z_end

    def move_joints(self, q: np.ndarray, speed: float, acceleration: float) -> None:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.robot.nq,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be {self.robot.nq} finite joint angles")
        if not self.robot.within_limits(q):
            raise SafetyViolation(f"joint target {np.round(q, 4).tolist()} is outside the joint limits")
        if not (0 < speed <= self.safety.max_joint_speed):
            raise SafetyViolation(f"joint speed {speed} is outside (0, {self.safety.max_joint_speed}]")
        if acceleration <= 0:
            raise SafetyViolation("joint acceleration must be > 0")
        self._motion_allowed()
        self._go(q, float(np.max(np.abs(q - self.q))) / speed + speed / acceleration)

    def descend_until_contact(self, speed: float, max_travel: float, force_threshold: float,
                              gripper: Gripper | None = None) -> ContactResult:
        s = self.safety
        # The controller's own bound: a probe watching the seal at up to max_descent_speed; an unwatched guarded
        # descent (the depth-guided approach's fast part, cell.safety.SafeArm.approach_until_contact) up to
        # max_approach_speed.
        limit = s.max_descent_speed if gripper is not None else max(s.max_descent_speed,
                                                                    getattr(s, "max_approach_speed", 0.0))
        if not (0 < speed <= limit):
            raise SafetyViolation(f"descent speed {speed} is outside (0, {limit}]")
        if not (0 < force_threshold <= self.safety.max_force):
            raise SafetyViolation(f"force threshold {force_threshold} is outside (0, {self.safety.max_force}]")
        if max_travel <= 0:
            raise ValueError("max_travel must be > 0")
        T0 = self.robot.fk(self.q) @ self.T_tcp_cup  # the cup's true pose (the descent is along base -z)
        if T0[:3, 2] @ np.array([0.0, 0.0, -1.0]) < np.cos(np.radians(5.0)):
            raise SafetyViolation("descend_until_contact needs the tool pointing down (tool z within 5 deg of -z)")
        self._motion_allowed()
        grip = self.gripper  # the cup is ours, whoever monitors it
        tip = T0[:3, 3]
        held = -1 if self.world.held is None else self.world.items[self.world.held[0]].body_id
        z_hit, geom, normal = self.world.cast_down(tip[:2] + self.disc, tip[2], SCENE, held)
        hit = np.isfinite(z_hit)
        comp = grip.compression
        gt = {"item": None, "optical_class": None, "item_index": -1, "early_retract": False}
        if hit[0]:  # the true surface under the cup's centre (the table is below everything)
            gt["surface_z"] = float(z_hit[0])
        # The controller bounds its configured TCP; the cup sits this much higher or lower.
        cup_dz = tip[2] - self.robot.fk(self.q)[2, 3]
        z_lowest = max(tip[2] - max_travel, self.safety.workspace.min[2] + cup_dz)
        if hit.any():
            k = int(np.nanargmax(np.where(hit, z_hit, -np.inf)))  # where the rim touches first
            z_top = float(z_hit[k])
            item = int(self.world.geom_item[geom[k]])
            gt.update(contact_z=z_top, item_index=item)
            if item >= 0:
                it = self.world.items[item]
                gt.update(item=it.name, optical_class=it.optical)
            touch = self._touch(z_hit, geom, normal, z_top, item, comp, gt)
        press = pressed(force_threshold, comp)  # where the force stops the descent
        if not hit.any() or z_top - press < z_lowest:  # nothing within reach: stop at the travel limit
            z_stop, reason = z_lowest, StopReason.TRAVEL_LIMIT
            grip.contact_force = 0.0 if not hit.any() or z_top < z_lowest else pushes(z_top - z_lowest, comp)
            touch = None
        else:
            z_stop, reason = z_top - press, StopReason.FORCE
        T = T0.copy()
        T[2, 3] = z_stop
        if touch is not None:
            grip.touch = Touch(touch.item, touch.seal_prob, touch.leak, T.copy())
            t_touch = self.world.time + descent_time(tip[2] - z_top, speed, to_rest=False)
            if grip.on and grip.try_seal(t_touch):
                # The vacuum builds after the seal: a descent watching the switch stops on it only if it trips
                # before the cup bottoms out; otherwise the force stops it and the seal shows a moment later.
                if gripper is not None and speed * grip.trip_delay() <= press:
                    # ...where the switch trips: the cup pressed only as far as the descent went meanwhile, less
                    # than a force stop's full compression (the label's bias depends on how the poke ended).
                    reason = StopReason.VACUUM_SEAL
                    grip.contact_force = 0.5 * force_threshold * (0.8 + 0.4 * self.rng.random())
                    T[2, 3] = z_top - speed * grip.trip_delay()
                    grip.touch.T_base_tool = T.copy()
                    if touch.item >= 0:
                        self.world.attach(touch.item, T)  # held from where the descent stopped
                else:
                    grip.contact_force = force_threshold * (1.0 + 0.1 * self.rng.random())
            elif self.rng.random() < self.early_retract:
                # a faulty force reading stops the descent before the cup touches: a noisy label
                T[2, 3] = min(z_top + self.rng.uniform(0.003, 0.03), tip[2])
                gt["early_retract"] = True
                grip.touch = None
                grip.contact_force = force_threshold * (1.0 + 0.05 * self.rng.random())
            else:
                grip.contact_force = force_threshold * (1.0 + 0.1 * self.rng.random())
                if touch.item >= 0:  # pressing on an item that did not seal nudges it
                    self.world.press(T[:3, 3], grip.contact_force)
        try:
            q = self.robot.ik(T @ np.linalg.inv(self.T_tcp_cup), self.q)
        except IKError as exc:
            raise SafetyViolation(f"contact pose at z={T[2, 3]:.4f} is unreachable: {exc}") from None
        travel = float(tip[2] - T[2, 3])
        self.q = q
        self.world.advance(descent_time(travel, speed, to_rest=reason == StopReason.TRAVEL_LIMIT))
        if reason == StopReason.VACUUM_SEAL:  # the switch has tripped, and the controller saw it a cycle later
            self.world.advance(max(t_touch + grip.trip_delay() + REACTION_S - self.world.time, 0.0))
        self.world.carry(T)
        # The truth a bench reads (cell/evaluation/probe_speed.py): how far past the first touch the cup went, and the
        # most it pushed: a force stop brakes into the surface (peak_force), a seal stop presses only the bellows.
        if hit.any():
            gt["press"] = max(z_top - float(T[2, 3]), 0.0)
        gt["peak_force"] = (0.0 if gt["early_retract"] or not hit.any() else pushes(gt["press"], comp)
                            if reason != StopReason.FORCE else peak_force(force_threshold, speed))
        if reason == StopReason.FORCE and touch is not None and not gt["early_retract"]:
            peak = peak_force(force_threshold, speed)
            if peak > self.force_limit:
                self._stopped = True
                raise ProtectiveStop(f"protective stop: {peak:.0f} N at the TCP, over the arm's force limit of "
                                     f"{self.force_limit:g} N (a contact at {speed:g} m/s); call recover() to resume")
        q_meas = q + self.encoder_noise * self.rng.standard_normal(q.shape)
        return ContactResult(q=q_meas, tcp_pose=self.robot.fk(q_meas), force=float(grip.contact_force),
                             reason=reason, travel=travel, vacuum=grip.vacuum_level(), ground_truth=gt)

    def _touch(self, z_hit, geom, normal, z_top, item, comp, gt) -> Touch:
        """Seal odds for the cup pressed onto the surface below. The whole footprint must lie on one
        item; a bellows cup tilts to meet a plane but its lip only bends so far, so what counts is the
        surface's departure from its best-fit plane (curvature, steps) and the plane's tilt; then the
        item's own seal odds and porosity."""
        hit = np.isfinite(z_hit)
        same = bool(hit.all()) and bool(np.all(self.world.geom_item[geom] == item))
        if hit.sum() >= 3:
            A = np.column_stack([self.disc[hit], np.ones(int(hit.sum()))])
            coef, *_ = np.linalg.lstsq(A, z_hit[hit], rcond=None)
            resid = z_hit[hit] - A @ coef
            spread = float(resid.max() - resid.min())
            tilt = float(np.arctan(np.hypot(coef[0], coef[1])))
        else:
            spread, tilt = np.inf, np.pi / 2
        # The lip conforms fully within the cup's compression and not at all beyond 2.5 times it.
        conform = max(comp, 1e-3)
        f_flat = float(np.clip(1.0 - (spread - conform) / (1.5 * conform), 0.0, 1.0))
        f_tilt = float(np.clip((self.max_tilt - tilt) / (0.5 * self.max_tilt), 0.0, 1.0))
        if item >= 0:
            it = self.world.items[item]
            base, leak = it.type.suction.seal_prob, it.type.suction.leak
        else:
            base, leak = 0.9, 0.0  # smooth plastic bin or table
        p = base * f_flat * f_tilt * (1.0 if same else 0.0)
        gt.update(flatness=spread if np.isfinite(spread) else None, tilt_deg=float(np.degrees(tilt)),
                  seal_prob=p)
        return Touch(item, p, leak, np.eye(4))

    # --- freedrive (a real UR's teach mode), which a simulated arm cannot offer
    def teach_mode(self) -> None:
        raise DriverError("the simulated arm has no freedrive: no hand can push it. Teach the bins by poking instead "
                          "(`cell teach bins --method poke`)")

    def end_teach_mode(self) -> None:
        """Nothing to end: teach_mode refuses."""
