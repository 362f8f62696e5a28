"""The ur_rtde interfaces to one UR controller, opened with retries and reopened after a drop; shared by
`URArm` and `URGripper`. Also the pose conversions between ur_rtde's [x, y, z, rx, ry, rz] (rotation
vector) and the contract's 4x4 T_base_tool.

ur_rtde 1.6 reports most failures as a False return rather than an exception (the control script is
not running, the arm is stopped), so every call goes through `call()`, which turns False or an exception
into the right `drivers.base` error. A command call can also block: ur_rtde waits for the script's answer
and, when its socket breaks, reconnects from inside the call, which against a pulled cable hangs for
minutes (a stopJ was seen to take more than 55 s). So `call()` runs each command on the connection's
worker thread with a hard deadline (ur_rtde releases the GIL while it waits): a call still blocked at its
deadline is abandoned, the connection counts as lost, and every later call fails at once with
`Disconnected` until `resync()` reaches the controller again (commands that cannot arrive are skipped; a
motion in progress is bounded by the controller: its travel limit and the RTDE watchdog). Getters that
read what ur_rtde's receive threads stored (getActualQ, isProgramRunning, getAsyncOperationProgressEx, ...)
return at once whatever the network does and are called directly; `lost_since()` tells from their
timestamps that nothing new came in. Its interfaces heal differently after a network drop: the control
interface reconnects by itself, the receive interface's thread dies (isConnected() turns False), the IO
interface only notices on its next write (which is lost), and the dashboard on its next reply. `ensure()`
and the gripper's read-back cover all four. The control interface's own reconnect, from its receive thread when
the network returns, kills the process it runs in (SIGSEGV): it runs in a child process
(`drivers.ur_control_process`), which is killed the moment the connection is rebuilt after a drop.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import logging
import os
import re
import socket
import tempfile
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.base import ArmUnreachable, Disconnected, DriverError, DriverTimeout, ProtectiveStop, SafetyViolation, StoppedOnController
from drivers.ur_control_process import ControlProcess
from drivers.ur_script import control_script, path_tool, ur_rtde_script

SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
STOPPED_MODES = {3, 5, 6, 7, 8, 9, 12, 13}  # motion is refused until someone clears these
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
RUNTIME_STATES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
log = logging.getLogger(__name__)

STALE_S = 0.5  # s without a new RTDE timestamp before the receive stream counts as dead
TCP_TOL = 1e-6  # m and rad: the controller's TCP must be the one set (it echoes the doubles back)
POWER_STEP_S = 30.0  # s to wait for power on -> IDLE and brake release -> RUNNING (a few seconds on a real arm)
# s a command may take before it is abandoned. The controller answers one within a few 2 ms cycles; a blocking
# stop takes its braking time (< 0.5 s at the driver's decelerations). A script upload waits for the program.
CALL_TIMEOUT_S = 1.0
UPLOAD_TIMEOUT_S = 6.0
PROBE_TIMEOUT_S = 1.0  # s a port probe waits for the dashboard's welcome line
RESYNC_WITHIN_S = 1.5  # s a motion or a reading waits for a dropped controller to answer again before it fails
# A silence of this fraction of the watchdog's period counts as this host's: packages also wait in the network and
# in the controller's input queue (an emulator on a loaded machine trips on a 30-50 ms host gap at 60 ms), and a
# gap that long is far outside a healthy host's cycle (2-4 ms). Longer gaps than this are the host's doing.
SILENCE_SHARE = 0.5

class RemoteControlOff(DriverError):
    """The controller is in local mode: it ignores uploaded scripts and refuses remote commands."""


class ArmNotReady(DriverError):
    """The arm is powered off, its brakes are engaged, or an emergency stop holds it."""


class RegistersInUse(DriverError):
    """The controller refused ur_rtde's RTDE input registers (IN_USE): a fieldbus or another client holds them."""


class ToolMismatch(DriverError):
    """The controller's TCP is not the one the driver set (a program restarted with the installation's)."""


class ModelMismatch(DriverError):
    """The controller is not the robot model the config names."""


class _Worker:
    """One thread that runs ur_rtde commands in order, so a caller can stop waiting for one (the call itself
    cannot be interrupted: an abandoned worker is left to finish, or hang, on its own)."""

    def __init__(self):
        self._jobs: list = []
        self._cv = threading.Condition()
        self.busy_since: float | None = None
        threading.Thread(target=self._run, name="ur-rtde-call", daemon=True).start()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._jobs:
                    self._cv.wait()
                fn, args, box, done = self._jobs.pop(0)
                self.busy_since = time.monotonic()
            try:
                box.append((True, fn(*args)))
            except BaseException as exc:  # handed to the caller
                box.append((False, exc))
            self.busy_since = None
            done.set()

    def run(self, fn, args, timeout: float):
        """(finished, (ok, value)) of fn(*args) within `timeout` s."""
        box, done = [], threading.Event()
        with self._cv:
            self._jobs.append((fn, args, box, done))
            self._cv.notify()
        if not done.wait(timeout):
            return False, None
        return True, box[0]


def expected_dashboard_model(model: str) -> tuple[str, str] | None:
    """(the family `get robot model` answers, the generation: "e-Series" or "CB3") for a built-in model
    name, None for a URDF path (nothing to compare). The dashboard names the family ("UR5" on a UR5e);
    PolyScope 5 means e-Series, 3 a CB3."""
    m = re.fullmatch(r"ur(\d+)(e?)", str(model).strip().lower())
    if m is None:
        return None
    e_series = bool(m.group(2)) or int(m.group(1)) in (15, 20, 30)  # those came only as e-Series (PolyScope 5)
    return f"UR{m.group(1)}", "e-Series" if e_series else "CB3"


# --------------------------------------------------------------------------------------------- poses
def _rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(r))
    K = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta ** 2 * K @ K


def _matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    # Tool-down poses sit near a half turn, where UR reports them: the angle comes from atan2 (exact at
    # both ends) and the axis from the skew part while sin(theta) still carries it (to ~1e-10).
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s, c = np.linalg.norm(w) / 2.0, (np.trace(R) - 1.0) / 2.0
    theta = float(np.arctan2(s, c))
    if s > 1e-6:
        return theta / (2.0 * s) * w
    if c > 0:
        return 0.5 * w
    B = (R + np.eye(3)) / 2.0  # theta ~ pi: R + I = 2 n n^T
    i = int(np.argmax(np.diag(B)))
    n = B[:, i] / np.sqrt(max(B[i, i], 1e-300))
    n = -n if w @ n < 0 else n
    return theta * n / np.linalg.norm(n)


def pose_to_matrix(pose) -> np.ndarray:
    """ur_rtde's [x, y, z, rx, ry, rz] -> 4x4 T_base_tool."""
    p = np.asarray(pose, float)
    if p.shape != (6,) or not np.all(np.isfinite(p)):
        raise DriverError(f"the controller reported a bad TCP pose {pose!r}")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rotvec_to_matrix(p[3:]), p[:3]
    return T


def matrix_to_pose(T) -> list[float]:
    """4x4 T_base_tool -> [x, y, z, rx, ry, rz]; refuses non-finite or non-rigid matrices."""
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SafetyViolation(f"pose must be a finite 4x4 matrix, got shape {T.shape} "
                              f"{'with NaN/inf' if T.shape == (4, 4) else ''}".rstrip())
    R = T[:3, :3]
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 or np.linalg.det(R) < 0 or np.any(T[3] != [0, 0, 0, 1]):
        raise SafetyViolation("pose is not a rigid transform (its rotation is not orthonormal)")
    return [*map(float, T[:3, 3]), *map(float, _matrix_to_rotvec(R))]


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.4f}" for x in v) + "]"


# ---------------------------------------------------------------------------------------- connection
def _sdk():
    try:
        import dashboard_client
        import rtde_control
        import rtde_io
        import rtde_receive
    except ImportError as exc:
        raise DriverError(f"ur_rtde is not installed ({exc}); install it with: pip install ur-rtde") from None
    return rtde_receive, rtde_control, rtde_io, dashboard_client


_OPEN: weakref.WeakSet[URConnection] = weakref.WeakSet()


@atexit.register
def _close_at_exit() -> None:
    """Close what is still open before the interpreter tears the interfaces down in arbitrary order."""
    for conn in list(_OPEN):
        conn._close_all()


class URConnection:
    """Dashboard, RTDE receive, control and IO interfaces of one controller. `control=False` opens only
    what reads state (dashboard and receive): nothing is uploaded and nothing can move."""

    def __init__(self, host: str, frequency: float = 500.0, retries: int = 5, backoff: float = 0.5,
                 control: bool = True, tcp_offset=None, holdoff: float = 5.0, payload=None,
                 upper_range: bool = False, robot_model: str | None = None):
        self.host, self.frequency, self.retries, self.backoff = host, float(frequency), int(retries), backoff
        self.with_control, self.tcp_offset, self.holdoff = control, tcp_offset, float(holdoff)
        self.payload = payload  # (kg, [cog x y z]) set with the TCP after every upload, or None
        self.held_kg = 0.0  # a held item's mass, added to the payload's (URArm.hold_mass)
        self.upper_range = bool(upper_range)  # ur_rtde's registers 24-47 instead of 0-23
        self.robot_model = robot_model  # checked against the dashboard's `get robot model` when given
        self.installation_tcp: list[float] | None = None  # what a fresh program started with (read at connect)
        self.dashboard = self.receive = self.control = self.io = None
        self.users = 0
        self._stamp = (None, 0.0)
        self.stop_seen: float | None = None  # when this client first saw the current stop (monotonic)
        self._io_dirty = False  # the IO interface's socket died and it has not been reconnected since
        self._worker = _Worker()
        self.lost = None  # why the connection counts as lost (a call was abandoned), until resync(): see `lost`
        self._abandoned: list = []  # interfaces a blocked call still uses: never touched or freed again
        self.watchdog_period: float | None = None  # 1/f of the RTDE watchdog this host set on the running program
        self.last_sent, self.missed_kick, self.last_gap = time.monotonic(), False, 0.0
        self.ended_by_host: bool | None = None  # whose stop ended the program: see program_running()
        self.longest_gap = 0.0  # s: this host's longest silence since it last set the watchdog
        # The descent watch (drivers.ur_script) of the running program: (threshold, seal, deceleration), or None
        # while ur_rtde's own script runs; and how often the program has started it (its register counts them).
        self.watch: tuple | None = None
        self.watch_starts = 0
        self._script_file: str | None = None  # the custom control script ur_rtde uploads (created here)
        self._rtde_script: str | None = None

    @property
    def lost(self) -> str | None:
        """Why the connection counts as lost (a call was abandoned, the controller went quiet), until resync()."""
        return self._lost

    @lost.setter
    def lost(self, why: str | None) -> None:
        # Lost: the control interface's process ends now, before the network can return and ur_rtde's own reconnect
        # crashes it (or uploads its script again, unasked). Its calls fail from here on; resync() builds a new one.
        self._lost = why
        if why is not None and self.control is not None:
            self.control.kill()

    # ---------------------------------------------------------------------------- open / close
    def open(self) -> None:
        """Open (once per user); retries with exponential backoff, then raises Disconnected."""
        self.users += 1
        if self.receive is not None:
            return
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                self._open_all()
                return
            except DriverError:
                self._close_all()
                self.users -= 1
                raise
            except Exception as exc:  # ur_rtde raises RuntimeError for refused connections
                last = exc
                self._close_all()
                if attempt < self.retries:
                    time.sleep(min(self.backoff * 2 ** attempt, 5.0))
        self.users -= 1
        raise Disconnected(f"UR controller at {self.host}: no connection after {self.retries + 1} tries ({last})")

    def _open_all(self) -> None:
        rtde_receive, rtde_control, rtde_io, dashboard_client = _sdk()
        _OPEN.add(self)
        self.dashboard = dashboard_client.DashboardClient(self.host)
        self.dashboard.connect()
        self.receive = rtde_receive.RTDEReceiveInterface(self.host, self.frequency, [], False, self.upper_range)
        if self.with_control:
            self.check_model()
            self.check_ready()
            self.check_remote()
            flags = int(rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT)
            if self.upper_range:
                flags |= int(rtde_control.RTDEControlInterface.FLAG_UPPER_RANGE_REGISTERS)
            self.control = self._sdk_open("RTDEControlInterface", ControlProcess, self.host, self.frequency, flags)
            self.watch = None  # a new interface uploads ur_rtde's own script
            if self.io is None:
                self.io = self._sdk_open("RTDEIOInterface", rtde_io.RTDEIOInterface, self.host, False,
                                         self.upper_range)
            # The program just started with the installation's TCP: note it, then set ours (also after a
            # reconnect: every upload starts a new program).
            self.program_started()
            self.installation_tcp = [float(v) for v in self.call("getTCPOffset", self.control.getTCPOffset)]
            self.apply_tool()
        self._stale()  # the first timestamp: staleness is measured from here

    def _sdk_open(self, name: str, cls, *args):
        """Construct a ur_rtde interface; the refusals that retrying cannot cure become one clear error."""
        try:
            return cls(*args)
        except RuntimeError as exc:
            text = str(exc)
            if "remote control" in text.lower():
                raise RemoteControlOff(self._remote_message()) from None
            if "already in use" in text.lower() or "IN_USE" in text:
                rng = "24-47" if self.upper_range else "0-23"
                fix = ("set arm.use_upper_range_registers: false, or free those registers" if self.upper_range else
                       "set arm.use_upper_range_registers: true (or disable the adapter in the installation)")
                raise RegistersInUse(f"UR controller at {self.host}: {name} was refused RTDE input registers {rng} "
                                     f"(IN_USE: a fieldbus adapter such as EtherNet/IP, PROFINET or MODBUS, or another "
                                     f"RTDE client holds them): {fix}") from None
            raise

    # ------------------------------------------------------------------------ controller state
    def _remote_message(self) -> str:
        return (f"UR controller at {self.host} is in local control: enable remote control on the teach pendant "
                "(the toggle at its top right) to let this driver run the arm")

    def in_remote_control(self) -> bool:
        """`is in remote control` (PolyScope 5.6 and later; older controllers have no local mode to be in)."""
        version = self.polyscope()
        if version is None or version < (5, 6):
            return True
        return bool(self.dash("isInRemoteControl"))

    def polyscope(self) -> tuple[int, int] | None:
        """(major, minor) of the dashboard's `PolyscopeVersion` ("URSoftware 5.11.1.108318 (Mar 25 2021)")."""
        m = re.search(r"(\d+)\.(\d+)", str(self.dash("polyscopeVersion")))
        return (int(m.group(1)), int(m.group(2))) if m else None

    def check_remote(self) -> None:
        if not self.in_remote_control():
            raise RemoteControlOff(self._remote_message())

    def readiness(self) -> str | None:
        """Why the arm cannot run a program (powered off, brakes on, e-stop), in words with the fix; None if
        it can."""
        r = self.receive
        mode, safety = int(r.getRobotMode()), int(r.getSafetyMode())
        if safety in (6, 7) or r.isEmergencyStopped():
            return (f"the arm is emergency-stopped ({SAFETY_MODES.get(safety, safety)}): release the e-stop button, "
                    "then power it on and release the brakes (`cell arm power-on --config C` or the pendant)")
        if mode == 7:
            return None
        if mode in (3, 4, 2):
            return (f"the arm is powered off (robot mode {ROBOT_MODES.get(mode, mode)}): power it on and release the "
                    "brakes (`cell arm power-on --config C` or the pendant)")
        if mode == 5:
            return ("the arm is powered on but its brakes are engaged (robot mode IDLE): release them "
                    "(`cell arm power-on --config C` or the pendant)")
        return f"robot mode is {ROBOT_MODES.get(mode, mode)}, not RUNNING: bring the arm to RUNNING on the pendant"

    def check_ready(self) -> None:
        why = self.readiness()
        if why is not None:
            raise ArmNotReady(f"UR controller at {self.host}: {why}")

    def model_mismatch(self) -> str | None:
        """Why the controller is not the configured robot model, or None (also None for a URDF model)."""
        want = expected_dashboard_model(self.robot_model) if self.robot_model else None
        if want is None:
            return None
        got = str(self.dash("getRobotModel")).strip()
        version = self.polyscope()
        gen = {5: "e-Series", 3: "CB3"}.get(version[0]) if version else None
        # e-Series dashboards answer the family ("UR5"); accept "UR5e" too, the generation comes from PolyScope
        if got.upper().removesuffix("E") != want[0] or (gen is not None and gen != want[1]):
            return (f"robot.model is {self.robot_model} ({want[0]}, {want[1]}) but the controller at {self.host} "
                    f"reports {got or '?'} ({gen or 'PolyScope ' + str(version)}): fix robot.model (its kinematics "
                    "label every poke)")
        return None

    def check_model(self) -> None:
        why = self.model_mismatch()
        if why is not None:
            raise ModelMismatch(why)

    # --------------------------------------------------------------------------------- the tool
    def apply_tool(self) -> None:
        """Set our TCP and payload on the running program (a program starts with the installation's), then
        read the TCP back."""
        if self.tcp_offset is not None:
            self.call("setTcp", self.control.setTcp, [float(v) for v in self.tcp_offset])
        self.apply_payload()
        self.verify_tool("after setting it")

    def apply_payload(self) -> None:
        """The tool's payload plus a held item's (`held_kg`, at the tool's centre of gravity: the item hangs
        under the cup, near the tool's axis), on the running program."""
        if self.payload is not None or self.held_kg:
            mass, cog = self.payload if self.payload is not None else (0.0, (0.0, 0.0, 0.0))
            self.call("setPayload", self.control.setPayload, float(mass) + self.held_kg, [float(v) for v in cog])

    def verify_tool(self, when: str = "before a motion", reapply: bool = False) -> None:
        """The program's TCP must be ours: refuse to move otherwise (every pose would be off by the
        difference, and the controller's safety limits with it). With `reapply`, a TCP that is the
        installation's means a program restart this driver did not see (ur_rtde reconnects and re-uploads
        by itself): set ours again, and check once more."""
        if self.tcp_offset is None:
            return
        got = [float(v) for v in self.call("getTCPOffset", self.control.getTCPOffset)]
        want = [float(v) for v in self.tcp_offset]

        def differs(a, b) -> bool:
            return max(abs(x - y) for x, y in zip(a, b)) > TCP_TOL

        if reapply and differs(got, want) and self.installation_tcp is not None and not differs(got, self.installation_tcp):
            log.warning("the control script restarted unseen (its TCP is the installation's): setting ours again")
            self.apply_tool()
            return
        if differs(got, want):
            raise ToolMismatch(f"the controller's TCP {_fmt(got)} is not robot.tool_offset {_fmt(want)} ({when}): the "
                               "control script restarted with the installation's TCP, or something else set it; "
                               "refusing to move")

    def restart_script(self, what: str) -> None:
        """Upload the control script again (it ended: a protective stop, a runtime error, a reconnect), wait
        for it, and set our TCP and payload on the new program."""
        self.check_remote()  # in local mode the upload is dropped without a word: say why instead
        self.call("reuploadScript", self.control.reuploadScript, timeout=UPLOAD_TIMEOUT_S)
        self.program_started()
        deadline = time.monotonic() + 5.0
        while not self.program_running():
            if time.monotonic() > deadline:
                raise DriverError(f"{what}: the control script did not restart ({self.describe_state()})")
            time.sleep(0.005)
        self.apply_tool()

    def use_watch(self, force_threshold: float, seal: str | None, deceleration: float) -> None:
        """Make the running program ur_rtde's script with this descent watch (drivers.ur_script): when another
        runs, write it to this connection's script file and have ur_rtde upload it (setCustomScriptFile: at once,
        and at every later upload), then set our TCP and payload on the new program."""
        want = (float(force_threshold), seal, float(deceleration))
        if self.watch == want and self.program_running():
            return
        self._write_script(want)
        self.check_remote()
        self.watch = None
        self.call("setCustomScriptFile", self.control.setCustomScriptFile, self._script_file, timeout=UPLOAD_TIMEOUT_S,
                  check=False)
        self.program_started()
        deadline = time.monotonic() + 5.0
        while not self.program_running():
            since = self.lost_since()  # ur_rtde returns once it has sent the file: the program's start is news to wait for
            if since is not None:
                self.lost = (f"the UR controller at {self.host} sent nothing for {since:.1f} s while the control script "
                             "was uploaded (network down or cable pulled?)")
                raise ArmUnreachable(self.lost)
            if time.monotonic() > deadline:
                raise DriverError(f"the control script with the descent watch did not start ({self.describe_state()})")
            time.sleep(0.005)
        self.apply_tool()
        self.watch = want

    def _write_script(self, want: tuple) -> None:
        """This connection's script file: ur_rtde's script with the descent watch `want` and the path's tool lines."""
        if self._rtde_script is None:
            version = self.polyscope() or (5, 11)
            self._rtde_script = ur_rtde_script(*version)
        mass, cog = self.payload if self.payload is not None else (0.0, (0.0, 0.0, 0.0))
        tool = path_tool(self.tcp_offset if self.tcp_offset is not None else (0.0,) * 6, float(mass) + self.held_kg, cog) \
            if self.tcp_offset is not None or self.payload is not None or self.held_kg else ""
        text = control_script(self._rtde_script, *want, tool=tool)
        folder = getattr(self.control, "folder", None)  # the control child's own: it goes with the child, however
        if folder is not None:                          # this host ends
            self._script_file = os.path.join(folder, "dbp-ur-control.script")
        elif self._script_file is None:
            fd, self._script_file = tempfile.mkstemp(prefix="dbp-ur-control-", suffix=".script")
            os.close(fd)
        with open(self._script_file, "w") as f:
            f.write(text)

    def prepare_path(self, force_threshold: float, deceleration: float) -> tuple:
        """Before ur_rtde's moveL(path), which uploads this connection's script file again with the path in it: the
        file with a force-only watch (a seal in free air must not stop a path) and today's TCP and payload (the new
        program starts with the installation's). Written, not uploaded, where ur_rtde already uses the file (the
        path's own upload takes it); else set (setCustomScriptFile uploads it once). Returns the watch the program
        will have: the caller sets `watch` to it once the path's upload is done."""
        want = (float(force_threshold), None, float(deceleration))
        if self.watch is None:
            self.use_watch(*want)
        else:
            self._write_script(want)
        return want

    def close(self) -> None:
        self.users = max(self.users - 1, 0)
        if self.users == 0:
            self._close_all()

    def _close_all(self, stop_script: bool = True) -> None:
        if self.lost is not None:
            self._abandon_interfaces()
        if self.control is not None and stop_script:
            self.call_quietly("stopScript", self.control.stopScript)
        if self.io is not None:
            if self._io_dirty or not self._reachable():
                # Its socket is dead: disconnect() would fail half-way and the destructor then throw and
                # abort the process (ur_rtde 1.6.5). Keep it alive forever instead; it holds one socket.
                ctypes.pythonapi.Py_IncRef(ctypes.py_object(self.io))
            else:
                self._quietly(self.io.disconnect)
        for iface in (self.control, self.receive, self.dashboard):
            if iface is not None:
                self._quietly(iface.disconnect)
        self.dashboard = self.receive = self.control = self.io = None
        self._io_dirty = False
        self.lost = None
        self.watch = None
        if self._script_file is not None:
            with contextlib.suppress(OSError):
                os.unlink(self._script_file)
            self._script_file = None

    def _quietly(self, fn: Callable, timeout: float = 2.0) -> None:
        """Close or disconnect something on the worker, errors swallowed (closing must not hide the error that
        brought us here); one that blocks past `timeout` is left to the worker, and the worker replaced."""
        finished, _ = self._worker.run(fn, (), timeout)
        if not finished:
            self._abandoned.append(fn)  # the bound method keeps its interface alive
            ctypes.pythonapi.Py_IncRef(ctypes.py_object(fn))
            self._worker = _Worker()

    @property
    def is_open(self) -> bool:
        return self.receive is not None

    def require(self, what: str, control: bool = False):
        if self.receive is None and self.users > 0:
            self.resync()
        if self.receive is None:
            raise Disconnected(f"{what}: not connected to the UR controller at {self.host} (call connect() first)")
        if control and self.control is None:
            raise DriverError(f"{what}: this connection to {self.host} is read-only (no control interface)")

    # ------------------------------------------------------------------------------ health
    def _stale(self) -> bool:
        try:
            stamp = self.receive.getTimestamp()
        except RuntimeError:
            return True
        now = time.monotonic()
        if stamp != self._stamp[0]:
            self._stamp = (stamp, now)
            return False
        return now - self._stamp[1] > STALE_S

    def ensure(self) -> None:
        """After a network drop, reconnect every interface (from this thread, with retries) and put the
        controller back as we left it (TCP, control script); raises Disconnected if it stays away."""
        if self.receive is None and self.users > 0:  # an earlier reconnect gave up: try again
            self.resync()
        self.require("ensure")
        dropped = self.lost is not None or not self.receive.isConnected() or self._stale()
        if self.control is not None and not self.control.isConnected():
            dropped = True
        if dropped:
            self.resync(within=RESYNC_WITHIN_S)  # a short outage is ridden out; a longer one pauses the cell

    def lost_since(self) -> float | None:
        """Seconds since the receive stream last brought a new package, if that is longer than STALE_S or the
        stream is down (a silent network: ur_rtde's cached state still looks fine); None while it flows."""
        if self.lost is not None or not self.receive.isConnected():
            return STALE_S if self._stamp[0] is None else time.monotonic() - self._stamp[1]
        return time.monotonic() - self._stamp[1] if self._stale() else None

    def _abandon_interfaces(self) -> None:
        """A call into the control interface is blocked for good: keep that interface (and the IO interface,
        whose destructor aborts the process on a dead socket) alive and untouched for ever, and open new ones."""
        self._end_control()
        for iface in (self.io, self.dashboard):
            if iface is not None:
                self._abandoned.append(iface)
                ctypes.pythonapi.Py_IncRef(ctypes.py_object(iface))
        self.io = self.dashboard = None
        self._io_dirty = False
        self._worker = _Worker()

    def _end_control(self) -> None:
        """End the control interface's process at once (a call blocked in it fails on the worker it was left to)."""
        if self.control is not None:
            self.control.kill()
            self.control = None

    def resync(self, within: float | None = None) -> None:
        """Reopen the interfaces once the controller answers again (a plain TCP probe of its ports comes
        first). ur_rtde 1.6.5 cannot safely reuse a receive or control interface whose reconnect failed
        part-way (the heap ends up corrupted), so those are rebuilt; the IO interface is reconnected in
        place instead, since discarding it while its socket is dead aborts the process (its destructor
        sends a pause on that socket and throws)."""
        if self.lost is not None:
            self._abandon_interfaces()  # a call may still be blocked in them: new ones, on a new worker
            self.lost = None
        self._end_control()  # now, while the network may still be down: a new one is built below
        self._io_dirty = self.io is not None or self._io_dirty
        last = None
        deadline = None if within is None else time.monotonic() + within
        retries = self.retries if within is None else 1 << 30  # with a deadline: as many as fit in it
        attempt = -1
        while attempt < retries:
            attempt += 1
            if self._reachable():
                try:
                    if self.io is not None:
                        ok, out = self._run("io reconnect", self.io.reconnect, (), UPLOAD_TIMEOUT_S)
                        if not ok:
                            raise out
                        self._io_dirty = False
                    for iface in (self.control, self.receive, self.dashboard):
                        if iface is not None:
                            self._quietly(iface.disconnect)
                    self.dashboard = self.receive = self.control = None
                    self._open_all()
                    self.lost = None
                    return
                except DriverError:
                    raise
                except Exception as exc:  # ur_rtde raises RuntimeError for refused connections
                    last = exc
            else:
                last = "its ports refuse connections or say nothing"
            pause = min(self.backoff * 2 ** attempt, 5.0)
            if deadline is not None:
                pause = min(pause / 2, deadline - time.monotonic())
                if pause <= 0:
                    break
            if attempt < retries:
                time.sleep(pause)
        self.lost = f"UR controller at {self.host}: lost the connection and could not reconnect ({last})"
        raise ArmUnreachable(f"{self.lost} after {attempt + 1} tries")

    def _reachable(self) -> bool:
        """The controller answers: its ports accept, and its dashboard says its welcome (behind a silent network
        a connection may be accepted on the way and then hear nothing; ur_rtde's constructors, which hold
        the GIL, would hang on it)."""
        for port in (29999, 30003, 30004):
            try:
                with socket.create_connection((self.host, port), timeout=PROBE_TIMEOUT_S) as sock:
                    if port == 29999:
                        sock.settimeout(PROBE_TIMEOUT_S)
                        if not sock.recv(64):
                            return False
            except OSError:
                return False
        return True

    def dash(self, name: str, *args) -> Any:
        """A dashboard command (on the worker, with its deadline), reconnecting the dashboard once if its
        connection broke."""
        if self.dashboard is None:
            self.resync()
        ok, out = self._run(name, getattr(self.dashboard, name), args, CALL_TIMEOUT_S)
        if ok:
            return out
        if not isinstance(out, RuntimeError) or "failure" in str(out).lower():  # the controller answered: no
            raise out
        for step in ("disconnect", "connect"):
            ok, exc = self._run(f"dashboard {step}", getattr(self.dashboard, step), (), CALL_TIMEOUT_S)
            if not ok:
                raise Disconnected(f"UR dashboard at {self.host}: cannot reconnect ({exc})") from None
        ok, out = self._run(name, getattr(self.dashboard, name), args, CALL_TIMEOUT_S)
        if not ok:
            raise out
        return out

    def dash_text(self, line: str) -> str:
        """A raw dashboard command line and its reply (`power on`), with the calls' deadline."""
        for name, fn, args in (("dashboard send", self.dashboard.send, (line + "\n",)),
                               ("dashboard receive", self.dashboard.receive, ())):
            ok, out = self._run(name, fn, args, CALL_TIMEOUT_S)
            if not ok:
                raise Disconnected(f"UR dashboard at {self.host}: {name} failed ({out})") from None
        return str(out).strip()

    # ------------------------------------------------------------------------------- state
    def safety_mode(self) -> int:
        return int(self.receive.getSafetyMode())

    def stopped(self) -> bool:
        s = bool(self.receive.isProtectiveStopped() or self.receive.isEmergencyStopped()
                 or self.safety_mode() in STOPPED_MODES)
        if not s:
            self.stop_seen = None
        elif self.stop_seen is None:
            self.stop_seen = time.monotonic()
        return s

    def paused(self) -> bool:
        """The program is paused or pausing (the pendant's or the dashboard's Pause): it answers no command."""
        return int(self.receive.getRuntimeState()) in (3, 4)

    def describe_state(self) -> str:
        r = self.receive
        return (f"robot mode {ROBOT_MODES.get(r.getRobotMode(), r.getRobotMode())}, safety mode "
                f"{SAFETY_MODES.get(r.getSafetyMode(), r.getSafetyMode())}, program "
                f"{RUNTIME_STATES.get(r.getRuntimeState(), r.getRuntimeState())}")

    # ------------------------------------------------------------------------------- calls
    def call(self, name: str, fn: Callable, *args, timeout: float = CALL_TIMEOUT_S, check: bool = True) -> Any:
        """Run one ur_rtde command on the worker thread, abandoning it after `timeout` s (the connection is
        then lost: see the module docstring); a False return (unless not `check`) or an exception becomes the
        matching driver error."""
        ok, out = self._run(name, fn, args, timeout)
        if name == "setWatchdog" and ok and out is not False:
            self.watchdog_period, self.missed_kick = 1.0 / float(args[0]), False  # a new bound from here
            self.longest_gap = 0.0
        if not ok:
            if isinstance(out, ValueError):  # ur_rtde's own range checks (speed, acceleration, NaN)
                raise SafetyViolation(f"{name}: ur_rtde refused the arguments: {out}") from None
            if isinstance(out, RuntimeError):
                self.fail(name, str(out))
            raise out
        if out is False and check:
            self.fail(name)
        return out

    def _run(self, name: str, fn: Callable, args, timeout: float) -> tuple[bool, Any]:
        """(ok, result or exception) of fn(*args) on the worker, within `timeout` s; marks the connection lost
        and raises Disconnected if it does not return. Notes when a command went out (the watchdog's kicks:
        any package carrying the command register feeds it)."""
        if self.lost is not None:
            raise ArmUnreachable(f"{name} skipped: {self.lost}")
        start = time.monotonic()
        finished, result = self._worker.run(fn, args, timeout)
        end = time.monotonic()
        if finished and result[0] and result[1] is not False:  # a package went out as it returned
            self.last_gap = end - self.last_sent
            self.longest_gap = max(self.longest_gap, self.last_gap)
            self.missed_kick = (self.watchdog_period is not None
                                and self.last_gap > SILENCE_SHARE * self.watchdog_period)  # the gap just before
            self.last_sent = end
        elif self.control is not None:  # nothing went out; an ended program: whose stop, decided by the silence
            with contextlib.suppress(Exception):  # up to this call's start (its wait was the controller's)
                self.program_running(at=start)
        if not finished:
            self._worker = _Worker()  # the blocked call keeps the old one
            if self.receive is not None and self.lost_since() is None and self._streaming():
                # The controller still streams (a new package within a few cycles): ur_rtde waits on a script that ended or paused under the call
                # (it gives up by itself after a few seconds). Not a lost connection: say what the program does.
                raise DriverTimeout(f"{name} blocked for more than {timeout:g} s while the controller answers "
                                    f"({self.describe_state()})")
            self.lost = (f"the UR controller at {self.host} stopped answering ({name} blocked for more than "
                         f"{timeout:g} s: network down or cable pulled?)")
            raise ArmUnreachable(self.lost)
        return result

    def _streaming(self, within: float = 0.05) -> bool:
        """Does a new receive package come in within `within` s? (A package that was on its way when the network
        went down does not count: the stream must move now.)"""
        try:
            first = self.receive.getTimestamp()
            deadline = time.monotonic() + within
            while time.monotonic() < deadline:
                time.sleep(0.002)
                if self.receive.getTimestamp() != first:
                    return True
        except RuntimeError:
            pass
        return False

    def host_went_silent(self, at: float | None = None) -> bool:
        """Was this host's latest silence (the gap before its last command, or the one since, up to `at` or
        now) longer than SILENCE_SHARE of the RTDE watchdog it set? Then a program found ended was ended by that
        watchdog, the host's own doing; otherwise something else stopped it. Only the latest gap counts: a
        hiccup earlier in the motion must not turn a person's Stop into the host's."""
        if self.watchdog_period is None:
            return False
        silent = (time.monotonic() if at is None else at) - self.last_sent
        return self.missed_kick or silent > SILENCE_SHARE * self.watchdog_period

    def program_started(self) -> None:
        """A new program runs: it has no watchdog yet (watchdogs end with the program)."""
        self.watchdog_period, self.missed_kick, self.ended_by_host = None, False, None
        self.watch_starts = 0

    def silence(self) -> str:
        """This host's longest silence under its watchdog, in words (for a stop it says it did not cause)."""
        if self.watchdog_period is None:
            return "no RTDE watchdog was set"
        return (f"this host's longest silence was {self.longest_gap * 1000:.0f} ms, its RTDE watchdog allows "
                f"{self.watchdog_period * 1000:.0f} ms")

    def program_running(self, at: float | None = None) -> bool:
        """Is the control script running (ur_rtde's cached status bit)? The first look that finds it ended
        decides, then and there, whose stop it was (`ended_by_host`): later the silence since would count."""
        running = bool(self.control.isProgramRunning())
        if not running and self.ended_by_host is None:
            self.ended_by_host = self.host_went_silent(at)
        return running

    def call_quietly(self, name: str, fn: Callable, *args, timeout: float = CALL_TIMEOUT_S) -> Any:
        """`call()` for cleanup: errors are swallowed (closing must not hide the error that brought us here)."""
        with contextlib.suppress(Exception):
            return self.call(name, fn, *args, timeout=timeout, check=False)
        return None

    def fail(self, name: str, detail: str = "") -> None:
        detail = f" ({detail})" if detail else ""
        try:
            # The control interface saw the failure on its own RTDE stream; the receive stream that
            # carries the safety bits may be a package or two behind: give it those packages.
            deadline = time.monotonic() + 0.1
            while not self.stopped() and time.monotonic() < deadline:
                time.sleep(0.002)
            stopped, state = self.stopped(), self.describe_state()
        except RuntimeError as exc:
            raise Disconnected(f"{name} failed{detail} and the controller at {self.host} is unreachable: "
                               f"{exc}") from None
        if stopped:
            raise ProtectiveStop(f"{name} refused: the arm is stopped ({state}); recover() clears a protective stop")
        if self.paused():
            raise StoppedOnController(f"{name} refused: program paused on the controller ({state}); a person "
                                      "decides: Play on the pendant, or `cell resume`")
        if self.lost_since() is not None:
            raise ArmUnreachable(f"{name} failed{detail}: the UR controller at {self.host} sends nothing "
                               f"(for {self.lost_since():.1f} s)")
        if not self.receive.isConnected() or (self.control is not None and not self.control.isConnected()):
            raise ArmUnreachable(f"{name} failed{detail}: lost the connection to the UR controller at {self.host}")
        raise DriverError(f"{name} returned False{detail}: {state}")
