"""Universal Robots arm through ur_rtde (RTDE control, receive and IO interfaces plus the dashboard client;
its suction tool is drivers.ur_gripper, on the same connections). Safety limits are the cell's business
(`cell.safety.SafeArm` checks every command before it gets here); this driver only refuses what cannot be a
pose at all (NaN, non-rigid).

`descend_until_contact` runs an asynchronous moveL to the travel limit, and the controller stops it: the running
program is ur_rtde's control script with a descent watch (drivers.ur_script, uploaded through ur_rtde's
setCustomScriptFile when a descent needs other values than the running one), started after the moveL
(startContactDetection); it watches the TCP force against the descent's threshold and, with a URGripper, its seal
input, each controller cycle, and calls stopj(STOP_DECELERATION) itself. The host kicks the watchdog and polls the
same force, seal and travel as a check of what the controller did: the watch's register says which stopped it
(`stopped_by` "controller"); a cause the host read first and the controller did not report within VERDICT_S, the
travel limit and a timeout are stopped from the host (stopContactDetection, then stopJ: a stop from the main thread
while the watch's stop holds the arm would be a runtime error). ur_rtde 1.6.5's stopJ returns nothing, so after
any stop the contact is trusted only once every joint stands (REST_SPEED within the braking time, else a
DriverError naming it). The joint angles it reports are read in the cycle that saw the stop (for a controller stop:
the package that carried the watch's verdict, a cycle after its cause). When the seal stopped it,
they are back-dated by the gripper's measured seal latency (`gripper.seal_latency_s`): the samples of the
descent are buffered on the host with their controller timestamps, and the one that much older than the moment
the arm stopped (`stop_stamp`: not the host's last sample, which a loaded host reads late) is where the cup
sealed (the switch reads a seal 50-300 ms after it forms, 2.5-15 mm of travel at 0.05 m/s).

A dead or stalled host cannot leave the arm pressing down: the descent is bounded on the controller's side three
times. The watch stops it at the force threshold (or the seal) whatever the host does: one cycle and the stopj's
braking past it (measured on the emulator with the host killed or frozen at 3 N, at 0.1 m/s: 0.45 mm past the
threshold's press, 24 N; the watchdog alone let it press 9.8 mm, 120 N). The moveL ends at the travel limit, and for
the descent the control script's RTDE watchdog (ur_rtde setWatchdog: `rtde_set_watchdog("input_int_register_0", f,
"stop")`) is set to f = `descent_watchdog_hz(speed)` and kicked every cycle; when no kick arrives for 1/f s the
controller stops the program and the arm brakes (which comes first when the host dies in the air). Bound: after the
host's last kick the tool descends at
most WATCHDOG_TRAVEL (3 mm up to 0.06 m/s; less below 0.03 m/s, where f stays at 10 Hz; v x 50 ms above
0.06 m/s, where f stays at the host-jitter cap of 20 Hz: 5 mm at 0.1 m/s, 12.5 mm at 0.25 m/s) plus its braking distance
(~v * w_lead / (2 * decel), the wrist leading at ~3 rad/s per m/s: ~1.5 mm at 0.1 m/s with the emulator's
10 rad/s^2, ~9 mm at 0.25 m/s), and never past z0 - max_travel. The same descent serves the depth-guided
approach's fast part (up to safety.max_approach_speed, 0.25 m/s by default, gripper None: the watch then watches
the force alone): its travel limit is the stand-off over the predicted surface, so a dead host leaves the cup at
the stand-off at worst, the moveL braking into it at DESCENT_ACCELERATION. A surface above the stand-off (an
overshoot) is met at speed and stopped by the watch at the threshold plus the stopj's braking (STOP_DECELERATION:
~3 mm at 0.25 m/s; ur_rtde's moveUntilContact brakes with stopl(3), v^2 / 6 = 10 mm at 0.25 m/s).
After the descent the watchdog is relaxed to IDLE_WATCHDOG_HZ, one kick a day: a host busy with inference or a
capture is never stopped by its own idle watchdog, whether a trip is a program stop or a protective stop on the
controller (sim_drivers/ur_emulator/script.py has what the manual says; docs/day-one-checklist.md how to check).

The speed slider and the controller's own speed scaling slow every motion down: moves run asynchronously
and time out by scaled time (a move at 30 % gets 1/0.3 as long); a scaling of 0 (slider at 0 %, a held
arm) is refused before a motion starts, and a motion stuck at 0 for STALLED_S ends with a timeout (a
descent returns reason TIMEOUT, so the poke is stored, never dropped).

Whose stop it was: a program that ended is restarted by the next motion only when this host's own silence
tripped its watchdog (URConnection records the gaps between its commands, `host_went_silent`). Any other stop
(the pendant's Stop, the dashboard, another client, a runtime error) or a Pause raises `StoppedOnController`,
and every motion refuses with it until `recover()` (a person's `cell resume`): the arm stays where it stopped.
A controller gone quiet (the receive stream stale, a command past its deadline) raises `ArmUnreachable`, and no
further command is sent (no stopJ either): the watchdog and the travel limit hold the arm.

A protective stop makes every motion fail with `ProtectiveStop` until
`recover()` waits out the controller's hold-off, unlocks it on the dashboard and re-uploads the control
script (a protective stop ends the script).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from drivers import ur_script
from drivers.base import (
    Arm,
    ArmUnreachable,
    ContactResult,
    DriverError,
    DriverTimeout,
    Gripper,
    ProgramStopped,
    ProtectiveStop,
    SafetyViolation,
    StoppedOnController,
    StopReason,
)
from drivers.path import BlendedPath, PathError
from drivers.ur_connection import (
    POWER_STEP_S,
    SAFETY_MODES,
    UPLOAD_TIMEOUT_S,
    ArmNotReady,
    URConnection,
    matrix_to_pose,
    pose_to_matrix,
)
from drivers.ur_gripper import URGripper

if TYPE_CHECKING:
    from drivers.config import URArmSection, URGripperSection

log = logging.getLogger(__name__)

DESCENT_ACCELERATION = 1.0  # m/s^2 of the descent's moveL (up to speed, and down again at the travel limit)
# rad/s^2 of the leading joint when a descent stops (stopJ, a joint stop: ur_rtde's stopL runs stopj too
# until an asynchronous stop was made; ur_rtde accepts up to 40): the wrist leads at ~3 rad/s per m/s of
# tool speed over the bins, so ~0.5 mm of braking at 0.1 m/s, ~0.05 mm at 0.03 m/s, ~3 mm at a fast approach's 0.25 m/s.
STOP_DECELERATION = 30.0
MOVE_STOP_DECELERATION = 3.0  # rad/s^2 when a move that timed out is stopped (it may be going fast)
REACHED_TOL = 1e-3  # m: a finished move must leave the tool this close to its target
TRAVEL_TOL = 1e-4  # m: the descent's moveL has reached its travel limit
WATCHDOG_TRAVEL = 0.003  # m the tool may descend between the host's last kick and the controller's stop
# The watchdog rate's range. Above: slack for host jitter, 50 ms (a Python host was seen to miss shorter
# watchdogs: docs/measurements.md); probing speeds up to 0.06 m/s stay under it.
WATCHDOG_HZ = (10.0, 20.0)
# After a descent the watchdog is relaxed to one kick a day (the script cannot remove a watchdog): a host busy with
# inference or a capture is never stopped by its own idle watchdog, whatever a trip does on the controller.
IDLE_WATCHDOG_HZ = 1.0 / 86400.0
VERDICT_S = 0.02  # s the host waits for the controller's watch to report a stop whose cause the host read first
ENDED_VERDICT_S = 0.5  # s the receive stream may run behind the control interface's in showing why a moveL ended
WATCH_START_S = 0.2  # s for the watch's start counter to show that startContactDetection took
REST_SPEED = 1e-3  # rad/s: every joint under this counts as standing still
REST_MARGIN_S = 0.1  # s beyond the braking time for the arm to come to rest after a stop
MOVE_TIME_FACTOR, MOVE_TIME_MARGIN = 2.0, 2.0  # a move times out after 2 x its nominal duration + 2 s
DESCENT_TIME_FACTOR, DESCENT_TIME_MARGIN = 1.5, 1.0  # (of scaled time: time x speed scaling)
MIN_SCALING = 1e-3  # below this the controller's speed scaling counts as 0: the arm does not move
STALLED_S = 5.0  # s a motion waits with its speed scaling at 0 before it ends with a timeout
POLL_S = 0.004  # s between looks at an asynchronous move
STOP_SETTLE_S = 0.1  # s the receive interface may lag the control interface in showing a protective stop
MOVING_M = 2e-4  # m above its rest pose that a buffered sample of a descent is still moving (a UR's pose noise: ~1e-5)
SPEED_SPAN_S = 0.01  # s of a descent's last moving samples its speed is read over (for `stop_stamp`)
PATH_TRIES = 3  # moveL(path) sends again when ur_rtde returned False with the path unsent (see URArm._send_path)


def stop_stamp(seen) -> float:
    """The controller time at which the buffered descent `seen` ((stamp, q, pose), oldest first) came to rest: where
    its last moving samples, carried on at their speed, reach the rest pose. Not the last sample's stamp: a host that
    reads the stop late (ur_rtde keeps only the newest package, so a late cycle's packages are gone) has its last
    sample from after the arm stopped. (Braking at STOP_DECELERATION from a descent's speed takes under 0.05 mm.)"""
    t_last, _, rest = seen[-1]
    z_rest = rest[2]
    moving = [(t, p[2]) for t, _, p in seen if p[2] > z_rest + MOVING_M]
    if len(moving) < 2:
        return float(t_last)
    tb, zb = moving[-1]
    ta, za = next(((t, z) for t, z in reversed(moving) if tb - t >= SPEED_SPAN_S), moving[0])
    if tb <= ta or za <= zb:
        return float(t_last)
    return float(min(tb + (zb - z_rest) * (tb - ta) / (za - zb), t_last))


def backdate(seen, latency: float):
    """(q, pose, how far back) of the newest buffered sample at least `latency` s of controller time before
    the arm stopped (`stop_stamp`): where the cup was when it sealed. The oldest sample if the buffer is shorter."""
    t_stop = stop_stamp(seen)
    for stamp, q, pose in reversed(seen):
        if t_stop - stamp >= latency - 1e-9:
            return q, pose, float(t_stop - stamp)
    stamp, q, pose = seen[0]
    return q, pose, float(t_stop - stamp)


def descent_watchdog_hz(speed: float) -> float:
    """The watchdog rate for a descent at `speed`: at most WATCHDOG_TRAVEL of silent descent, within WATCHDOG_HZ
    (at a fast approach's 0.25 m/s the jitter cap decides: 50 ms, 12.5 mm)."""
    return float(np.clip(speed / WATCHDOG_TRAVEL, *WATCHDOG_HZ))


def nominal_duration(length: float, speed: float, acceleration: float) -> float:
    """Seconds a trapezoidal move of `length` at `speed` and `acceleration` takes at 100 % speed."""
    if length <= 0:
        return 0.0
    if length * acceleration < speed * speed:  # never reaches full speed
        return 2.0 * float(np.sqrt(length / acceleration))
    return length / speed + speed / acceleration


class URArm(Arm):
    def __init__(self, host: str = "127.0.0.1", frequency: float = 500.0, connect_retries: int = 5,
                 tcp_offset=None, holdoff: float = 5.0, read_only: bool = False,
                 connection: URConnection | None = None, payload=None, upper_range: bool = False,
                 robot_model: str | None = None):
        self._conn = connection or URConnection(host, frequency, connect_retries, control=not read_only,
                                                tcp_offset=tcp_offset, holdoff=holdoff, payload=payload,
                                                upper_range=upper_range, robot_model=robot_model)
        self._last_contact: str | None = None  # how the last motion, a descent, ended on a contact (see _ready)
        # Why the program is stopped or paused by something other than this host (the pendant): until recover(),
        # nothing restarts it (see _ready).
        self._foreign_stop: str | None = None
        self.stopped_by: str | None = None  # who stopped the last descent: "controller" (its watch) or "host"
        self._deadline_stamp: tuple = (None, None)  # (a deadline, the receive timestamp when it passed): see _past

    @classmethod
    def from_config(cls, a: URArmSection, tool_offset, read_only: bool = False, robot_model: str | None = None) -> URArm:
        """The arm of its config section (`arm.kind: ur`, drivers.config); `tool_offset` is the TCP the driver
        sets on the controller (the robot section's tool_offset: x y z rx ry rz) with the section's payload
        after every script upload; `robot_model` (robot.model) is checked against the controller's model."""
        return cls(a.host, a.frequency_hz, a.connect_retries, list(tool_offset), a.protective_stop_holdoff_s,
                   read_only, payload=(a.payload_kg, list(a.payload_cog)), upper_range=a.use_upper_range_registers,
                   robot_model=robot_model)

    @property
    def connection(self) -> URConnection:
        return self._conn

    def connect(self) -> None:
        self._conn.open()

    def close(self) -> None:
        self._conn.close()

    def hold_mass(self, kg: float) -> None:
        """The held item's mass into the controller's payload (set again with the tool after every upload)."""
        super().hold_mass(kg)
        self._conn.held_kg = self.held_kg
        self._conn.require("hold_mass", control=True)
        self._conn.apply_payload()

    # ----------------------------------------------------------------------------------- state
    def _recv(self, what: str):
        self._conn.require(what)
        self._conn.ensure()
        return self._conn.receive

    def joint_positions(self) -> np.ndarray:
        return np.asarray(self._recv("joint_positions").getActualQ(), float)

    def joint_speeds(self) -> np.ndarray:
        return np.asarray(self._recv("joint_speeds").getActualQd(), float)

    def tcp_pose(self) -> np.ndarray:
        return pose_to_matrix(self._recv("tcp_pose").getActualTCPPose())

    def tcp_force(self) -> np.ndarray:
        return np.asarray(self._recv("tcp_force").getActualTCPForce(), float)

    def safety_mode(self) -> str:
        m = self._recv("safety_mode").getSafetyMode()
        return SAFETY_MODES.get(m, str(m))

    def state(self) -> str:
        self._recv("state")
        return self._conn.describe_state()

    def is_protective_stopped(self) -> bool:
        self._recv("is_protective_stopped")
        return self._conn.stopped()

    # ---------------------------------------------------------------------------------- motion
    def _ready(self, what: str) -> URConnection:
        c = self._conn
        c.require(what, control=True)
        c.ensure()
        contact, self._last_contact = self._last_contact, None
        if c.stopped():
            if c.readiness() is not None and c.safety_mode() in (6, 7):
                c.check_ready()  # an e-stop: a person must release it, recover() cannot
            # RTDE does not say why it stopped (the pendant does). Stopped right after a contact, the likely
            # cause is the cup pressed on past the controller's force limit while the host stopped it late.
            hint = (f"; it stopped after the last descent's contact ({contact}): if the pendant names a force limit, "
                    "the descent was stopped late (an overloaded host, or a descent_speed too fast for "
                    "arm.frequency_hz)") if contact else ""
            raise ProtectiveStop(f"{what} refused: the arm is stopped ({c.describe_state()}); call recover(){hint}")
        c.check_ready()  # powered off or brakes engaged (the pendant, a power failure): say so
        if self._foreign_stop is not None:
            raise StoppedOnController(f"{what} refused: {self._foreign_stop}")
        if c.paused():
            raise self._stopped_by_other(f"{what} refused: the program is paused on the controller ({c.describe_state()})")
        if not c.program_running():
            if not c.ended_by_host:  # the pendant's Stop, the dashboard, another client, a runtime error
                raise self._stopped_by_other(f"{what} refused: the program was stopped on the controller, not by "
                                             f"this host's watchdog ({c.silence()}; {c.describe_state()})")
            c.restart_script(what)  # its own watchdog stopped it; the new program has the installation's TCP: set ours
        else:
            c.verify_tool(f"before {what}", reapply=True)
        return c

    def _stopped_by_other(self, message: str) -> StoppedOnController:
        """Note a stop or pause this host did not cause (nothing restarts the program until recover())."""
        self._foreign_stop = (f"program stopped on the controller: {message}; a person decides (the pendant's Play, "
                              "or `cell resume`)")
        return StoppedOnController(self._foreign_stop)

    def _gone(self, what: str) -> None:
        """Raise if the controller has gone quiet or the program is no longer ours to run: paused, lost."""
        c = self._conn
        since = c.lost_since()
        if since is not None or not c.control.isConnected():
            # No command now (ur_rtde would reconnect from inside it and block): the arm is the controller's. The
            # interfaces count as lost: ur_rtde's own threads may be reconnecting them, and disconnecting one then
            # crashes the process (seen: SIGSEGV), so resync() leaves them be and opens new ones.
            gap = f"sent nothing for {since:.1f} s" if since is not None else "dropped the control connection"
            c.lost = c.lost or (f"{what}: the UR controller at {c.host} {gap} (network down or cable pulled?); the arm "
                                "is left to its watchdog and travel limit")
            raise ArmUnreachable(c.lost)
        if c.paused():
            raise self._stopped_by_other(f"{what}: the program was paused on the controller mid-motion "
                                         f"({c.describe_state()})")

    @staticmethod
    def _wait(cond, timeout: float, message: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise DriverError(message)
            time.sleep(0.005)

    def _check_reached(self, what: str, target: np.ndarray, get) -> None:
        """After a move returned: two fresh receive packages later, the arm must be at its target (the
        receive stream is a separate connection and may lag the control interface by a package)."""
        r = self._conn.receive
        seen, deadline = {r.getTimestamp()}, time.monotonic() + 0.2
        while len(seen) < 3 and time.monotonic() < deadline:
            time.sleep(0.001)
            seen.add(r.getTimestamp())
        err = float(np.max(np.abs(get() - target)))
        if err >= REACHED_TOL:
            if self._conn.stopped():
                raise ProtectiveStop(f"{what}: the arm stopped before reaching its target "
                                     f"({self._conn.describe_state()})")
            raise DriverError(f"{what} returned but the arm is {err:.4f} off its target")

    # -------------------------------------------------------------------------- speed scaling
    def speed_scaling(self) -> float:
        """The fraction of programmed speed the controller runs motions at: speed slider x the trajectory
        limiter's scaling (ur_rtde getSpeedScalingCombined; their product on versions without it)."""
        return self._scaling(self._recv("speed_scaling"))

    @staticmethod
    def _scaling(r) -> float:
        if hasattr(r, "getSpeedScalingCombined"):
            return float(r.getSpeedScalingCombined())
        return float(r.getSpeedScaling()) * float(r.getTargetSpeedFraction())

    def _zero_scaling(self, what: str) -> str:
        r = self._conn.receive
        slider = float(r.getTargetSpeedFraction())
        if slider < MIN_SCALING:
            return (f"{what}: the speed slider is at 0 % (the controller would hold the arm still): set it on "
                    "the teach pendant, or set it remotely (RTDEIOInterface.setSpeedSlider) in remote control")
        return (f"{what}: the controller's speed scaling is 0 with the speed slider at {slider * 100:.0f} % (a "
                f"safeguard stop, a pause or a safety limit holds the arm: {self._conn.describe_state()})")

    def _require_scaling(self, what: str) -> float:
        s = self.speed_scaling()
        if s < MIN_SCALING:
            raise DriverError(self._zero_scaling(what))
        return s

    @staticmethod
    def _async_done(ctl, before: int) -> bool:
        """Has the asynchronous operation started after `before` (an operationId) finished? The script's
        move thread may report its start a tick after the command returned: until then the id is unchanged."""
        status = ctl.getAsyncOperationProgressEx()
        return status.operationId() != before and not status.isAsyncOperationRunning()

    def _follow(self, what: str, nominal: float, before: int, during=None) -> None:
        """Wait for the asynchronous move started after operation `before`, kicking the watchdog and calling
        `during()` (if given) each cycle; it may take MOVE_TIME_FACTOR x `nominal` + MOVE_TIME_MARGIN seconds
        of scaled time. Should `during` raise, the arm is stopped before the error goes on."""
        c = self._conn
        ctl = c.control
        budget = nominal * MOVE_TIME_FACTOR + MOVE_TIME_MARGIN
        scaled, zero_since, t0 = 0.0, None, time.monotonic()
        last = t0
        while True:
            self._kick(what)
            if self._async_done(ctl, before):
                return
            self._mid_motion(what, "move", during, " (its RTDE watchdog stops it when this host sends nothing for too long)")
            now = time.monotonic()
            s = self._scaling(c.receive)
            scaled += (now - last) * s
            last = now
            zero_since = None if s >= MIN_SCALING else (zero_since or now)
            if zero_since is not None and now - zero_since > STALLED_S:
                self._stop(MOVE_STOP_DECELERATION)
                raise DriverTimeout(self._zero_scaling(f"{what} stalled for {STALLED_S:g} s"))
            if scaled > budget:
                self._stop(MOVE_STOP_DECELERATION)
                raise DriverTimeout(f"{what} did not finish in {budget:.1f} s of scaled time ({now - t0:.1f} s at "
                                    f"speed scaling {s:.2f}); stopped it")
            time.sleep(POLL_S)

    def _mid_motion(self, what: str, noun: str, during, why_ended: str = "", cleanup=None) -> None:
        """Each cycle of a watched motion: the caller's `during()` (an error from it stops the arm, after `cleanup`),
        then the connection, a protective stop and the program, each a one-line error naming `what`."""
        c = self._conn
        if during is not None:
            try:
                during()
            except BaseException:
                if cleanup is not None:
                    cleanup()
                self._stop(MOVE_STOP_DECELERATION)
                raise
        self._gone(what)
        if c.stopped():
            raise ProtectiveStop(f"{what}: the arm stopped mid-{noun} ({c.describe_state()}); call recover()")
        if not c.program_running():
            raise self._program_ended(f"{what}: the control script stopped mid-{noun}{why_ended}")

    def _kick(self, what: str) -> None:
        """Feed the RTDE watchdog; not into a program that has ended or paused (ur_rtde would wait on it)."""
        c = self._conn
        self._gone(what)
        if c.program_running():
            self._command(what, "kickWatchdog", c.control.kickWatchdog)

    def _command(self, what: str, name: str, fn, *args):
        """A command of a motion: a program that ended under it (between the look in _ready and the command)
        is said as such (whose stop it was), not as a bare False."""
        try:
            return self._conn.call(name, fn, *args)
        except (ProtectiveStop, StoppedOnController, ArmUnreachable, SafetyViolation):
            raise
        except DriverError:
            if not self._conn.program_running():
                raise self._program_ended(f"{what}: the control script stopped before {name} ran") from None
            raise

    def _stop(self, deceleration: float) -> bool | None:
        """stopJ, when it can arrive: not to a controller that has gone quiet or a program that is paused or
        over (its watchdog or its stop has stopped the arm already). True once sent (ur_rtde 1.6.5's stopJ returns
        nothing: whether the arm stopped is for its joint speeds to say), None if skipped."""
        c = self._conn
        if c.lost is not None or c.lost_since() is not None or c.paused() or not c.program_running():
            return None
        try:
            c.call("stopJ", c.control.stopJ, deceleration, False, check=False)
        except ArmUnreachable:
            return None
        return True

    def _program_ended(self, message: str, reading: str = "") -> DriverError:
        """What to raise when the control script ended mid-motion: a protective stop ends it too, and the
        receive interface may show the stop a few packages after the control interface saw the program go,
        so look again for STOP_SETTLE_S before calling it a program stop (which the daemon rides out).
        `reading` (", reading 31 N after 4.2 mm") goes into a protective stop's message."""
        c = self._conn
        c.program_running()  # decides whose stop it was, if no look has yet
        silent = bool(c.ended_by_host)
        deadline = time.monotonic() + STOP_SETTLE_S
        while time.monotonic() < deadline:
            if c.stopped():
                return ProtectiveStop(f"{message.split(':', 1)[0]}: the arm stopped mid-motion{reading} "
                                      f"({c.describe_state()}); call recover()")
            time.sleep(POLL_S)
        if not silent:  # this host kicked its watchdog in time: someone else stopped the program
            return self._stopped_by_other(f"{message.split(':', 1)[0]}: the program stopped mid-motion{reading}, and not "
                                          f"by this host's watchdog ({c.silence()}; {c.describe_state()})")
        return ProgramStopped(message)

    @staticmethod
    def _check_speeds(what: str, speed: float, acceleration: float) -> None:
        for name, v in (("speed", speed), ("acceleration", acceleration)):
            if not (np.isfinite(v) and v > 0):  # ur_rtde takes 0, and the move would never end
                raise SafetyViolation(f"{what}: {name} must be a positive number, got {v}")

    def move_to(self, pose: np.ndarray, speed: float, acceleration: float) -> None:
        self._move_l(pose, speed, acceleration)

    def move_to_while(self, pose: np.ndarray, speed: float, acceleration: float, during) -> None:
        self._move_l(pose, speed, acceleration, during)
        during()  # a move too short for one poll still gets its look

    def _move_l(self, pose: np.ndarray, speed: float, acceleration: float, during=None) -> None:
        target = matrix_to_pose(pose)  # refuses NaN and non-rigid poses before anything is sent
        self._check_speeds("move_to", speed, acceleration)
        c = self._ready("move_to")
        self._require_scaling("move_to")
        start = pose_to_matrix(c.receive.getActualTCPPose())
        goal = pose_to_matrix(target)
        turn = np.arccos(np.clip((np.trace(start[:3, :3].T @ goal[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
        length = max(float(np.linalg.norm(goal[:3, 3] - start[:3, 3])), 0.1 * float(turn))  # a turn: 0.1 m/rad
        before = c.control.getAsyncOperationProgressEx().operationId()
        self._command("move_to", "moveL", c.control.moveL, target, float(speed), float(acceleration), True)
        self._follow("moveL", nominal_duration(length, float(speed), float(acceleration)), before, during)
        self._check_reached("moveL", np.asarray(target[:3]), lambda: np.asarray(c.receive.getActualTCPPose()[:3]))

    def move_path(self, path, force_threshold: float | None = None, during=None) -> ContactResult | None:
        """ur_rtde's moveL(path) (asynchronous): one movel per waypoint with its blend radius, run by the controller as
        one blended motion. ur_rtde uploads the program again with the path in exec_move_path (a new program: the
        file, URConnection.prepare_path, sets our TCP and payload ahead of the movels, and its watch is force-only).
        With `force_threshold`, once the tool goes down from the last corner (into its blend, on to the final straight
        stretch) the controller's descent watch is started (as a descent's, startContactDetection): a surface met there
        stops the arm on the controller, and the contact is returned (reason FORCE). A force the host reads first and
        the controller does not report within VERDICT_S is stopped from the host. The move times out by scaled time, as
        every move; `during()` is called each cycle (as move_to_while's). The F/T sensor is zeroed before the upload,
        the arm at rest (the emulator keeps the zero across programs; that a real controller does too is not verified
        here)."""
        what = "move_path"
        path = list(path)
        rows = [[*matrix_to_pose(w.pose), float(w.speed), float(w.acceleration), float(w.blend)] for w in path]
        if force_threshold is not None and not (np.isfinite(force_threshold) and force_threshold > 0):
            raise SafetyViolation(f"{what}: force_threshold must be a positive number, got {force_threshold}")
        c = self._ready(what)
        r, ctl = c.receive, c.control
        self._require_scaling(what)
        try:
            bp = BlendedPath(pose_to_matrix(r.getActualTCPPose()), path, what)
        except PathError as exc:
            raise SafetyViolation(str(exc)) from None
        threshold = float(force_threshold) if force_threshold is not None else (c.watch[0] if c.watch else 1e6)
        want = c.prepare_path(threshold, STOP_DECELERATION)
        if force_threshold is not None:
            self._command(what, "zeroFtSensor", ctl.zeroFtSensor)
        try:
            self._send_path(what, rows)
        except BaseException:
            c.watch = None  # the program may or may not be the path's: the next descent uploads its own
            raise
        c.watch = want
        before = 0  # the new program's async operations count from 0: the path is its first
        z_straight = float(bp.pose_at_s(bp.s_descent)[2, 3])
        corner = np.asarray(path[-2].pose if len(path) > 1 else bp.start, float)
        z_watch = float(corner[2, 3]) - 1e-3  # a mm under the last corner: the descent has begun
        reg = ur_script.WATCH_STATE_REG + (24 if c.upper_range else 0)
        budget = bp.duration * MOVE_TIME_FACTOR + MOVE_TIME_MARGIN
        watching, by_controller, seen_at, ended_at, reason = False, False, None, None, None
        scaled, zero_since, last = 0.0, None, time.monotonic()
        while True:
            self._kick(what)
            # The watch's verdict first: the pose and force read after it are of its package or newer (read before
            # it, a package landing between the reads gave a contact the force of a moment before the stop).
            state = int(r.getOutputIntRegister(reg)) if watching else 0
            pose, force = r.getActualTCPPose(), float(np.linalg.norm(r.getActualTCPForce()[:3]))
            now = time.monotonic()
            if state in (ur_script.BY_FORCE, ur_script.BY_SEAL):
                reason, by_controller = StopReason.FORCE, True
                break
            if watching and force >= threshold:
                seen_at = seen_at or now
                if now - seen_at > VERDICT_S:
                    log.warning("move_path: the host read %.1f N that the controller's watch did not report in %.0f ms: "
                                "stopping from the host", force, VERDICT_S * 1000)
                    reason = StopReason.FORCE
                    break
            elif self._async_done(ctl, before):
                if not watching or state == ur_script.MOVE_ENDED:
                    break
                ended_at = ended_at or now  # the watch's verdict on the same cycle may lag on this stream
                if self._past(ended_at + ENDED_VERDICT_S):
                    break
            elif force_threshold is not None and not watching and pose[2] <= z_watch:
                self._start_watch(what)
                watching = True
            self._mid_motion(what, "path", during, cleanup=self._end_watch)
            s = self._scaling(r)
            scaled += (now - last) * s
            last = now
            zero_since = None if s >= MIN_SCALING else (zero_since or now)
            if scaled > budget or (zero_since is not None and now - zero_since > STALLED_S):
                self._end_watch()
                self._stop(MOVE_STOP_DECELERATION)
                raise DriverTimeout(f"{what} did not finish in {budget:.1f} s of scaled time; stopped it")
            time.sleep(POLL_S)
        if reason is None:
            if watching:
                self._end_watch()
            self._check_reached(what, np.asarray(rows[-1][:3]), lambda: np.asarray(r.getActualTCPPose()[:3]))
            return None
        if not by_controller:
            self._end_watch()
            self._stop(STOP_DECELERATION)
        self._await_rest(what, "the controller's watch" if by_controller else "the host's stopJ")
        q, pose = r.getActualQ(), r.getActualTCPPose()
        self._last_contact = f"stopped on force at {force:.0f} N, on a path at {path[-1].speed:g} m/s"
        self.stopped_by = "controller" if by_controller else "host"
        return ContactResult(np.asarray(q, float), pose_to_matrix(pose), force, reason, float(z_straight - pose[2]))

    def _send_path(self, what: str, rows: list) -> None:
        """ur_rtde's moveL(path), asynchronous: it stops the program, uploads it again with the path in exec_move_path,
        waits for the program-running bit and sends the path. On a loaded host its look can be stale (the old program's
        bit, the stop's runtime state): sendCommand then clears the command and returns False, the path unsent (seen on
        the emulator under load). Once the new program runs and the arm stands where it was, it is sent again (up to
        PATH_TRIES); an arm that moves after all runs the path. By its joints: the TCP pose of a new program whose
        path never ran is the installation's TCP's, off ours though the arm stands."""
        c = self._conn
        r = c.receive
        start = np.asarray(r.getActualQ(), float)
        for _ in range(PATH_TRIES):
            ok = c.call("moveL", c.control.moveL, rows, True, check=False, timeout=UPLOAD_TIMEOUT_S)  # an upload inside
            c.program_started()  # a new program: no watchdog, no watch started yet
            if ok is not False:
                return
            deadline = time.monotonic() + 2.0
            while not c.program_running() and time.monotonic() < deadline:
                time.sleep(POLL_S)
            c.program_started()
            if c.stopped():
                raise ProtectiveStop(f"{what}: the arm is stopped ({c.describe_state()}); call recover()")
            time.sleep(0.05)
            moving = float(np.max(np.abs(r.getActualQd()))) >= REST_SPEED
            if moving or float(np.max(np.abs(np.asarray(r.getActualQ()) - start))) > REACHED_TOL:
                return  # the path was taken after all
            log.warning("%s: ur_rtde's moveL(path) returned False with the arm at rest (the program %s): sending it again",
                        what, "running" if c.program_running() else "not running")
        raise DriverError(f"{what}: ur_rtde's moveL(path) failed {PATH_TRIES} times, the arm at rest where it was "
                          f"({c.describe_state()})")

    def move_joints(self, q: np.ndarray, speed: float, acceleration: float) -> None:
        q = np.asarray(q, float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise SafetyViolation(f"move_joints: q must be 6 finite joint angles, got {q.tolist()}")
        self._check_speeds("move_joints", speed, acceleration)
        c = self._ready("move_joints")
        self._require_scaling("move_joints")
        length = float(np.max(np.abs(q - np.asarray(c.receive.getActualQ()))))
        before = c.control.getAsyncOperationProgressEx().operationId()
        self._command("move_joints", "moveJ", c.control.moveJ, q.tolist(), float(speed), float(acceleration), True)
        self._follow("moveJ", nominal_duration(length, float(speed), float(acceleration)), before)
        self._check_reached("moveJ", q, lambda: np.asarray(c.receive.getActualQ()))

    def descend_until_contact(self, speed: float, max_travel: float, force_threshold: float,
                              gripper: Gripper | None = None) -> ContactResult:
        for name, v in (("speed", speed), ("max_travel", max_travel), ("force_threshold", force_threshold)):
            if not (np.isfinite(v) and v > 0):
                raise SafetyViolation(f"descend_until_contact: {name} must be a positive number, got {v}")
        what = "descend_until_contact"
        c = self._ready(what)
        r, ctl = c.receive, c.control
        self._require_scaling(what)
        seal_watch = getattr(gripper, "seal_watch", None)  # a gripper wired to this controller: its seal is watched there
        c.use_watch(force_threshold, seal_watch() if callable(seal_watch) else None, STOP_DECELERATION)
        self._command(what, "zeroFtSensor", ctl.zeroFtSensor)
        start = list(r.getActualTCPPose())
        z0, limit = start[2], [*start[:2], start[2] - float(max_travel), *start[3:]]
        budget = (nominal_duration(max_travel, speed, DESCENT_ACCELERATION) * DESCENT_TIME_FACTOR
                  + DESCENT_TIME_MARGIN)
        hz = descent_watchdog_hz(speed)
        reg = ur_script.WATCH_STATE_REG + (24 if c.upper_range else 0)
        reason, by_controller, stopped, seen_at, ended_at = None, False, None, None, None
        self._command(what, "setWatchdog", ctl.setWatchdog, hz)  # from here the host must kick at least every 1/hz s
        try:
            self._kick(what)
            before = ctl.getAsyncOperationProgressEx().operationId()
            self._command(what, "moveL", ctl.moveL, limit, float(speed), DESCENT_ACCELERATION, True)
            self._start_watch(what)
            scaled, zero_since = 0.0, None
            last = time.monotonic()
            latency = float(getattr(gripper, "seal_latency_s", 0.0) or 0.0)
            seen: deque = deque(maxlen=max(2, int(latency * self._conn.frequency * 2) + 8))  # (stamp, q, pose)
            while reason is None:
                cycle = ctl.initPeriod()
                self._kick(what)
                state = int(r.getOutputIntRegister(reg))  # the controller's watch, in the package of the joints below
                q, pose, wrench = r.getActualQ(), r.getActualTCPPose(), r.getActualTCPForce()
                seen.append((r.getTimestamp(), q, pose))
                force, travel = float(np.linalg.norm(wrench[:3])), z0 - pose[2]
                now = time.monotonic()
                s = self._scaling(r)
                scaled += (now - last) * s
                last = now
                zero_since = None if s >= MIN_SCALING else (zero_since or now)
                host_saw = (StopReason.VACUUM_SEAL if gripper is not None and gripper.has_seal()
                            else StopReason.FORCE if force >= force_threshold else None)
                if state in (ur_script.BY_FORCE, ur_script.BY_SEAL):  # the controller stopped the arm itself
                    reason = StopReason.FORCE if state == ur_script.BY_FORCE else StopReason.VACUUM_SEAL
                    by_controller = True
                elif host_saw is not None:
                    # The controller sees the same a package earlier; give its verdict a few packages to arrive.
                    seen_at = seen_at or now
                    if now - seen_at > VERDICT_S:
                        log.warning("descend_until_contact: the host read a stop (%s at %.1f N) that the controller's "
                                    "watch did not report in %.0f ms: stopping from the host", host_saw.value, force,
                                    VERDICT_S * 1000)
                        reason = host_saw
                elif travel >= max_travel - TRAVEL_TOL:
                    reason = StopReason.TRAVEL_LIMIT
                elif scaled > budget or (zero_since is not None and now - zero_since > STALLED_S):
                    reason = StopReason.TIMEOUT
                elif c.stopped():
                    raise ProtectiveStop(f"descend_until_contact: the arm stopped mid-descent, reading {force:.0f} N "
                                         f"after {travel * 1000:.1f} mm ({c.describe_state()})")
                elif not c.program_running():
                    raise self._program_ended("descend_until_contact: the control script stopped mid-descent (its RTDE "
                                              f"watchdog stops it when this host sends nothing for {1.0 / hz:.3f} s)",
                                              f", reading {force:.0f} N after {travel * 1000:.1f} mm")
                elif state == ur_script.MOVE_ENDED:
                    reason = StopReason.TRAVEL_LIMIT  # the moveL ended: at the limit, within the controller's accuracy
                elif self._async_done(ctl, before):
                    # The control interface's stream (its own connection, in the child process) can show the
                    # moveL's end before this receive stream carries the watch's verdict from the same cycle
                    # (a loaded host): the verdict, force, seal or the move's end, is awaited, not guessed.
                    ended_at = ended_at or now
                    if self._past(ended_at + ENDED_VERDICT_S):
                        raise DriverError(f"{what}: the moveL ended {travel * 1000:.1f} mm down, short of its "
                                          f"{max_travel * 1000:.1f} mm, and the controller's watch reported no "
                                          f"cause in {ENDED_VERDICT_S:.1f} s (output_int_register_{reg} reads "
                                          f"{state}): the contact reading is not trusted")
                if reason is None:
                    ctl.waitPeriod(cycle)  # (also while awaiting the verdict: one buffered sample per cycle)
        finally:
            # The controller's watch holds the arm after its own stop: a stop from here would be a second thread's
            # motion (a runtime error). Otherwise end the watch, then stopJ. On an error the watchdog stays fast:
            # unless the host kicks it, it stops the program soon. Nothing to a controller gone quiet or a program
            # paused or over: it cannot arrive, and the arm has stopped.
            if not by_controller:
                self._end_watch()
                stopped = self._stop(STOP_DECELERATION)
        if not by_controller and stopped is None:  # skipped: the program ended (or paused) while the descent ended
            self._gone(what)
            if not c.program_running():
                raise self._program_ended("descend_until_contact: the control script stopped as the descent ended")
        self._await_rest(what, "the controller's watch" if by_controller else "the host's stopJ")
        if c.program_running():  # a stop while braking ended the program, and its watchdog: the result stands
            self._command(what, "setWatchdog", ctl.setWatchdog, IDLE_WATCHDOG_HZ)
        vacuum = gripper.vacuum_level() if gripper is not None else 0.0
        back = 0.0
        if reason == StopReason.VACUUM_SEAL and latency > 0:
            q, pose, back = backdate(seen, latency)
            travel = z0 - pose[2]
        if reason in (StopReason.FORCE, StopReason.VACUUM_SEAL):
            self._last_contact = f"stopped on {reason.value} at {force:.0f} N, descending at {speed:g} m/s"
        self.stopped_by = "controller" if by_controller else "host"
        return ContactResult(np.asarray(q, float), pose_to_matrix(pose), force, reason, float(travel), float(vacuum),
                             backdated_s=back)

    def _start_watch(self, what: str) -> None:
        """Start the controller's descent watch (startContactDetection runs the program's contact thread) and see
        its start counter show that it took: a program without the watch never counts."""
        c = self._conn
        c.watch_starts += 1
        self._command(what, "startContactDetection", c.control.startContactDetection)
        reg = ur_script.WATCH_STARTS_REG + (24 if c.upper_range else 0)
        deadline = time.monotonic() + WATCH_START_S
        while (got := int(c.receive.getOutputIntRegister(reg))) != c.watch_starts:
            if self._past(deadline):
                raise DriverError(f"{what}: the controller's descent watch did not start (output_int_register_{reg} reads "
                                  f"{got}, not {c.watch_starts}): the running program is not drivers/ur_script.py's")
            self._kick(what)
            time.sleep(POLL_S)

    def _past(self, deadline: float) -> bool:
        """Past `deadline` with news from the controller since (packages after it): what the receive stream shows
        then is the controller's answer, not a stream gone quiet (the watchdog kicks in the callers' loops raise
        ArmUnreachable once it is stale)."""
        now = time.monotonic()
        if now <= deadline:
            return False
        r = self._conn.receive
        if self._deadline_stamp[0] != deadline:
            self._deadline_stamp = (deadline, r.getTimestamp())
        return r.getTimestamp() != self._deadline_stamp[1] and now - deadline > 2.0 / self._conn.frequency

    def _end_watch(self) -> None:
        """stopContactDetection (ends the watch thread), when it can arrive (see _stop)."""
        c = self._conn
        if c.lost is not None or c.lost_since() is not None or c.paused() or not c.program_running():
            return
        with contextlib.suppress(ArmUnreachable):
            c.call("stopContactDetection", c.control.stopContactDetection, check=False)

    def _await_rest(self, what: str, stop: str) -> None:
        """The contact reading is trusted only once the arm stands: every joint under REST_SPEED within the braking
        time of the fastest one (at STOP_DECELERATION) plus REST_MARGIN_S. Else a DriverError naming it."""
        r = self._conn.receive
        qd = np.abs(np.asarray(r.getActualQd(), float))
        deadline = time.monotonic() + float(np.max(qd)) / STOP_DECELERATION + REST_MARGIN_S
        while float(np.max(qd)) >= REST_SPEED:
            if self._past(deadline):
                raise DriverError(f"{what}: the arm still moves after {stop} (joint speeds up to {np.max(qd):.3f} rad/s "
                                  f"past the braking time): the stop did not take; the contact reading is not trusted")
            self._kick(what)  # the descent's fast watchdog still runs: the host is here
            time.sleep(POLL_S)
            qd = np.abs(np.asarray(r.getActualQd(), float))

    def recover(self) -> None:
        c = self._conn
        c.require("recover", control=True)
        c.ensure()
        if c.stopped():
            mode = c.safety_mode()
            if mode in (6, 7):
                c.check_ready()  # an e-stop: names the button and the power-on that follows
            if mode != 3:
                raise ProtectiveStop(f"recover: the arm is in {SAFETY_MODES.get(mode, mode)}; only a protective stop "
                                     "can be cleared remotely, a person must clear this one")
            c.check_remote()  # local mode refuses the unlock: say so instead of retrying it
            wait = c.stop_seen + c.holdoff - time.monotonic() if c.stop_seen else c.holdoff
            if wait > 0:
                time.sleep(wait)  # the controller refuses to unlock within its hold-off after the stop
            deadline = time.monotonic() + max(c.holdoff, 1.0) + 5.0
            while True:
                try:
                    c.dash("closeSafetyPopup")
                    c.dash("unlockProtectiveStop")
                    break
                except RuntimeError as exc:
                    if time.monotonic() > deadline:
                        raise ProtectiveStop(f"recover: the controller would not unlock the protective stop: "
                                             f"{exc}") from None
                    time.sleep(0.25)
            try:
                self._wait(lambda: not c.stopped(), 2.0, "")
            except DriverError:
                raise ProtectiveStop(f"recover: still stopped after unlocking ({c.describe_state()})") from None
        c.check_ready()
        if c.paused():
            c.dash("stop")  # a person chose to resume the cell: end the paused program, start ours again
            self._wait(lambda: not c.program_running(), 2.0, "recover: the paused program did not stop")
        self._foreign_stop = None
        if not c.program_running():
            try:
                c.restart_script("recover")  # a protective stop ended the program; the new one needs our TCP
            except DriverError:
                if c.stopped():  # a protective stop that showed only now (the receive interface lags): say so
                    raise ProtectiveStop(f"recover: the arm is in a protective stop ({c.describe_state()}); "
                                         "call recover() again after its hold-off") from None
                raise


    def power_on(self, timeout: float = POWER_STEP_S) -> str:
        """Power the arm on and release its brakes (dashboard `power on`, `brake release`), waiting for each
        robot mode; the arm may jerk as the brakes let go, so the caller confirms with a person first.
        Refuses in local mode and under an e-stop. Returns what it did, in words."""
        c = self._conn
        c.require("power_on")
        c.check_remote()
        r = c.receive
        if c.safety_mode() in (6, 7) or r.isEmergencyStopped():
            c.check_ready()  # names the e-stop
        done = []
        for command, reply, modes, target in (("power on", "Powering on", (3, 4, 2), (5, 7)),
                                              ("brake release", "Brake releasing", (5,), (7,))):
            if int(r.getRobotMode()) not in modes:
                continue
            answer = c.dash_text(command)
            if not answer.startswith(reply):
                raise ArmNotReady(f"UR controller at {c.host}: `{command}` refused: {answer}")
            deadline = time.monotonic() + timeout
            while int(r.getRobotMode()) not in target:
                if time.monotonic() > deadline or c.safety_mode() != 1:
                    raise ArmNotReady(f"UR controller at {c.host}: `{command}` did not finish in {timeout:g} s "
                                      f"({c.describe_state()})")
                time.sleep(0.05)
            done.append(command)
        c.check_ready()
        return ", ".join(done) if done else "already running"

    # ------------------------------------------------------------------------------- freedrive
    def teach_mode(self) -> None:
        """Freedrive (ur_rtde teachMode, the script's teach_mode()): the arm goes slack and a person moves it by
        hand while the host reads its TCP. It cannot follow a trajectory until `end_teach_mode` (a motion
        command then fails); a protective stop or anything else that ends the program ends it too."""
        c = self._ready("teach_mode")
        c.call("teachMode", c.control.teachMode)

    def end_teach_mode(self) -> None:
        """Back to position control: the arm holds where the person left it. Nothing to do when the program
        has ended (and teach mode with it)."""
        c = self._conn
        c.require("end_teach_mode", control=True)
        c.ensure()
        if c.program_running():
            c.call("endTeachMode", c.control.endTeachMode)


def build_ur(arm: URArmSection, gripper: URGripperSection, tool_offset,
             robot_model: str | None = None) -> tuple[URArm, URGripper]:
    """The arm and its suction tool sharing one set of connections to the controller."""
    ur_arm = URArm.from_config(arm, tool_offset, robot_model=robot_model)
    return ur_arm, URGripper.from_config(gripper, arm=ur_arm)
