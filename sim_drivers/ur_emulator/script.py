"""ur_rtde's control script (rtde_control.script), emulated: no URScript interpreter, but its register
protocol, tick for tick, so the unmodified RTDEControlInterface drives the emulated arm.

The protocol (ur_rtde 1.6): the client writes a command id to input_int_register_0 (+ offset) with its
arguments in input_double_register_0.. and input_int_register_1..; the script answers on
output_int_register_0: 1 = ready for a command, 2 = done with it. Each tick (the script's sync()) the
main loop reads the command: 'realtime' ones (speedl, servoj, tool_contact, ...) are processed and
signal ready at once; others run once (blocking moves take many ticks), signal done, and are not run
again until the client has cleared the register to 0. Results go to output_int_register_1 and
output_double_register_0..5; async progress to output_int_register_2. Command 255 ends the script.

Stops (ur_rtde 1.6.5's script, read from what RTDEControlInterface uploads): stopL and stopJ share
exec_stopl_stopj, which kills an async move and then runs `stopj` or `stopl` by the global `stop_type`,
0 (stopj) until an asynchronous stop sets it to 1, whichever of the two was called; speedStop picks by
the last speed command's type. A killed async move hands its velocity to the stop that follows.

Watchdog (cmd 35): `rtde_set_watchdog("input_int_register_<offset>", f, "stop")` -- an input package
that carries the command register feeds it (kickWatchdog sends command 0 in a package of its own); when
none arrives for 1/f s (wall clock: it times the host, whatever the emulator's time scale), the program
stops and the arm brakes with `PROGRAM_STOP_DECELERATION`. Watchdogs end with the program. Nothing
else stops a running speedl: a client that disconnects or goes silent leaves the script, and the speed
it last set, running.

What a real controller does on a trip, as documented: the URScript manual (SW 5.19, rtde_set_watchdog,
https://www.universal-robots.com/manuals/EN/HTML/SW5_19/Content/prod-scriptmanual/G5/rtde_set_watchdog_variable_name.htm)
gives the actions "ignore", "pause" (the default) and "stop" the program, and "all watchdogs are removed on program
stop": a program stop or a pause, not a protective stop (the safety system is not involved; the emulator's safety
mode stays NORMAL). "pause" is emulated as the pendant's Pause. Neither the manual nor the RTDE guide says how long
after 1/f the controller acts, nor whether packages of other RTDE clients (a receive-only client, the IO interface)
count: the watchdog watches one input variable, which only the control interface writes, so the emulator counts
that variable's packages alone and acts in the tick after 1/f. docs/day-one-checklist.md has the command that
measures both on a real cell. ur_rtde's script only ever sets "stop"; after a descent the driver relaxes it to one
kick a day, so neither action can hit a host that is merely busy.

The descent watch (a contact_thread that watches force and seal, drivers/ur_script.py) is read from the program
text and run by sim_drivers.ur_emulator.watch; with ur_rtde's own contact_thread, commands 62-64 are not emulated.
"""

from __future__ import annotations

import logging
import re
import time

import numpy as np

from drivers.path import Waypoint
from kinematics import matrix_to_rotvec, pose_from_xyz_rotvec
from sim_drivers.ur_emulator.motion import JointMove, LinearMove, MotionError, PathMove, SpeedJ, SpeedL, StopJ, StopL, UntilContact
from sim_drivers.ur_emulator.watch import RunningWatch, Watch
from sim_drivers.ur_emulator.watch import parse as parse_watch

log = logging.getLogger("ur_emulator")

READY, DONE = 1, 2
REALTIME = {6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
# Commands that make the arm follow a trajectory or a force: "the robot will not be able to follow a trajectory
# (eg. a movej)" in teach mode (ur_rtde's teachMode docs, after URScript's teach_mode). The emulator makes one a
# runtime error, which ends the program and teach mode with it: the client's call fails, the arm stays put.
TRAJECTORIES = {1, 2, 3, 4, 5, 6, 9, 10, 11, 12, 13, 45, 51}
STOP_SCRIPT, CONTACT_DETECTED = 255, 254
# s (wall clock) from a program's upload to its first read of the command register: a controller compiles a program
# before it runs (UR does not publish how long; ~0.1 s or more is typical). Packages the host sent before the upload
# land meanwhile: ur_rtde's movePath stops the old program (command 255) and clears the register before it uploads
# the new one, and on separate sockets the clear may arrive a little after the program (a loaded host). Without this
# the new program would read the stale 255 and end at once.
PROGRAM_START_S = 0.05
NAMES = {1: "movej", 2: "movej_ik", 3: "movel", 4: "movel_fk", 7: "force_mode_stop", 8: "zero_ftsensor",
         9: "speedj", 10: "speedl", 15: "speed_stop", 16: "servo_stop", 17: "set_payload", 18: "teach_mode",
         19: "end_teach_mode", 29: "set_tcp",
         30: "get_inverse_kin_args", 31: "protective_stop", 33: "stopl", 34: "stopj", 35: "set_watchdog",
         36: "is_pose_within_safety_limits", 37: "is_joints_within_safety_limits", 38: "get_joint_torques",
         40: "get_tcp_offset", 43: "get_forward_kin", 44: "get_forward_kin_args", 46: "get_inverse_kin",
         47: "is_steady", 51: "move_until_contact", 25: "tool_contact", 26: "get_steptime",
         62: "start_contact_detection", 63: "stop_contact_detection", 64: "read_contact_detection",
         27: "get_actual_joint_positions_history", 45: "move_path", 58: "get_actual_tool_flange_pose",
         255: "stop_script"}
# ur_rtde's movePath injects its path into exec_move_path (the program is uploaded again with it): a movel per
# waypoint (Path::toScriptCode, "\tmovel(p[x,y,z,rx,ry,rz],a=A,v=V,r=R)"), each after a signal_async_progress(i)
_NUM = r"-?[\d.]+(?:e[-+]?\d+)?"
_MOVEL = re.compile(rf"movel\(p\[({_NUM}(?:,\s*{_NUM}){{5}})\],\s*a=({_NUM}),\s*v=({_NUM}),\s*r=({_NUM})\)$")
_SET_TCP = re.compile(rf"set_tcp\(p\[({_NUM}(?:,\s*{_NUM}){{5}})\]\)$")
_SET_PAYLOAD = re.compile(rf"set_payload\(({_NUM}),\s*\[({_NUM}(?:,\s*{_NUM}){{2}})\]\)$")


def program_name(text: str) -> str | None:
    """The name of a URScript program (`def name():` at column 0), or None for plain script lines."""
    m = re.search(r"^def\s+(\w+)\s*\(\s*\)\s*:", text, re.M)
    return m.group(1) if m else None


def _offset(text: str, kind: str) -> int:
    # ur_rtde injects the offset right after the comment: "global reg_offset_int = # int register offset\n0"
    m = re.search(rf"reg_offset_{kind}\s*=\s*#[^\n]*\n\s*(\d+)", text)
    return int(m.group(1)) if m else 0


def _watchdog_call(text: str, off_i: int) -> tuple[str, str]:
    """The register and action of the script's rtde_set_watchdog for this register offset (ur_rtde 1.6:
    input_int_register_0, or _24 with the upper range, and "stop")."""
    found = re.findall(r'rtde_set_watchdog\(\s*"(input_int_register_(\d+))"\s*,[^,]*,\s*"(\w+)"', text)
    calls = {int(n): (var, action) for var, n, action in found}
    return calls.get(off_i, calls.get(0, (f"input_int_register_{off_i}", "stop")))


def move_path_body(text: str) -> list[tuple[str, list[float]]] | str:
    """The statements of the program's exec_move_path, as ("movel", [x..rz, a, v, r]), ("set_tcp", pose) and
    ("set_payload", [m, cx, cy, cz]); a string says which line the emulator does not run."""
    m = re.search(r"^( *)def exec_move_path\(\):\n(.*?)^\1end$", text, re.M | re.S)
    if m is None:
        return "the program has no exec_move_path"
    out = []
    for line in m.group(2).splitlines():
        line = line.strip()
        if not line or line.startswith("#") or line.startswith("textmsg(") or line.startswith("signal_async_progress("):
            continue
        if (g := _MOVEL.match(line)) is not None:
            pose = [float(v) for v in g.group(1).split(",")]
            out.append(("movel", [*pose, float(g.group(2)), float(g.group(3)), float(g.group(4))]))
        elif (g := _SET_TCP.match(line)) is not None:
            out.append(("set_tcp", [float(v) for v in g.group(1).split(",")]))
        elif (g := _SET_PAYLOAD.match(line)) is not None:
            out.append(("set_payload", [float(g.group(1)), *[float(v) for v in g.group(2).split(",")]]))
        else:
            return f"exec_move_path's line {line!r} is not emulated"
    return out


def _T(pose) -> np.ndarray:
    return pose_from_xyz_rotvec(pose[:3], pose[3:6])


def _pose(T: np.ndarray) -> list[float]:
    return [*T[:3, 3], *matrix_to_rotvec(T[:3, :3])]


class ControlScript:
    def __init__(self, ctl, text: str):
        self.ctl, self.arm = ctl, ctl.arm
        self.off_i, self.off_d = _offset(text, "int"), _offset(text, "float")
        self.move_path = move_path_body(text)  # what cmd 45 runs (ur_rtde injects it into the uploaded program)
        self.executing = False
        self.blocking = None  # the motion process_cmd waits on
        self.blocking_cmd = 0
        self.internal_cmd = 0
        self.speed = None  # the speed thread's motion while speeding
        self.async_move = None
        self.async_wr_count = self.async_op_id = 0
        self.stop_type = 0  # the script's global: 0 = stopj, 1 = stopl (set by an asynchronous stop)
        self.watchdog = None  # (variable, min frequency, action, monotonic time it was set)
        self._watch_var, self._watch_action = _watchdog_call(text, self.off_i)
        watch = parse_watch(text)
        self.watch = watch if isinstance(watch, Watch) else None  # the descent watch of its contact_thread, if any
        self.contact = None  # a RunningWatch while the contact thread runs
        self.contact_step_back = self.watch_starts = 0
        if self.watch is not None:  # the program's first lines clear the watch's registers
            self.write_out(self.watch.state_reg, 0)
            self.write_out(self.watch.starts_reg, 0)
        self._async_progress(-1)
        self._write_int(0, READY)
        self._starts_at = time.monotonic() + PROGRAM_START_S

    @staticmethod
    def understands(text: str) -> str | None:
        """None if the emulator runs this program, else why not."""
        if "rtde_cmd()" not in text or "signal_ready" not in text:
            return "it is not ur_rtde's control script"
        watch = parse_watch(text)
        return watch if isinstance(watch, str) else None

    def write_out(self, k: int, v: int) -> None:
        """write_output_integer_reg(k, v): the script's own register offset applies."""
        self._write_int(k, v)

    # ---------------------------------------------------------------------------- registers
    def _i(self, k: int) -> int:
        return self.ctl.in_int(k + self.off_i)

    def _d(self, k: int) -> float:
        return self.ctl.in_double(k + self.off_d)

    def _ds(self, k: int, n: int = 6) -> list[float]:
        return [self._d(k + j) for j in range(n)]

    def _write_int(self, k: int, v: int) -> None:
        self.ctl.out_int[k + self.off_i] = int(v)

    def _write_doubles(self, values) -> None:
        for j, v in enumerate(values):
            self.ctl.out_double[j + self.off_d] = float(v)

    def _async_progress(self, value: int) -> None:
        """write_async_progress_register: op id, write count, running bit and progress in one int."""
        self.async_wr_count = (self.async_wr_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self._write_int(2, reg)

    # ---------------------------------------------------------------------------------- loop
    def step(self, dt: float, paused: bool = False) -> None:
        """One sync() of the script's main loop; `paused`: the program is paused and runs nothing (its
        watchdog still counts: the controller checks it, not the script)."""
        if self.watchdog is not None and self._watchdog_expired():
            return
        if paused or time.monotonic() < self._starts_at:
            return
        if self.contact is not None:  # the contact thread runs beside the main loop, on the last tick's state
            self.contact.step(self.ctl, self.arm, self.ctl.snapshot)
        if self.async_move is not None and self.arm.motion is not self.async_move:
            self.async_move = None
            self._async_progress(-1)
        if self.blocking is not None:
            if self.arm.motion is self.blocking:
                return  # still inside process_cmd
            self.blocking = None
            self._done(self.blocking_cmd)
            return
        cmd = self._i(0)
        if cmd == 0:
            cmd, self.internal_cmd = self.internal_cmd, 0
        if cmd in REALTIME:
            self._process(cmd)
            self._write_int(0, READY)
        elif cmd == 0:
            self.executing = False
            self._write_int(0, READY)
        elif not self.executing:
            self.executing = True
            self._process(cmd)
            if self.blocking is None:
                self._done(cmd)

    def _done(self, cmd: int) -> None:
        if cmd == STOP_SCRIPT:
            self.ctl.stop_program("received stop script")
        else:
            self._write_int(0, DONE)

    def _block(self, cmd: int, motion) -> None:
        self.arm.motion = motion
        self.blocking, self.blocking_cmd = motion, cmd

    def _stop_async(self, keep_velocity: bool = False) -> None:
        """stop_async_move(): kill the move thread; the stop the script runs next starts from its velocity."""
        if self.async_move is not None:
            if self.arm.motion is self.async_move:
                if keep_velocity:
                    self.arm.motion = None
                else:
                    self.arm.halt()
            self.async_move = None
            self._async_progress(-1)

    def stop_async_for_watch(self) -> None:
        """The watch's stop_async_move(): its stop takes over at the arm's velocity."""
        if self.speed is not None and self.arm.motion is self.speed:
            self.arm.motion = None
        self.speed = None
        self._stop_async(keep_velocity=True)

    def _contact_cmd(self, cmd: int) -> None:
        """start (62), stop (63) and read (64) contact detection: the program's contact_thread."""
        if self.watch is None:
            self.ctl.message(f"command {cmd} ({NAMES[cmd]}) with ur_rtde's own contact_thread is not emulated; signalled done")
            return
        if cmd in (62, 63) and self.contact is not None:
            if self.contact.holds_arm(self.arm):
                self.arm.halt()  # a thread killed mid-stop: its motion ends at once
            self.contact = None
        if cmd == 62:
            self.watch_starts += 1
            self.contact = RunningWatch(self, self.watch, self.watch_starts)
        else:
            self._write_int(1, self.contact_step_back)

    def _stopl_stopj(self, cmd: int) -> None:
        """exec_stopl_stopj (cmd 33 stopl, 34 stopj): see the module docstring for `stop_type`."""
        a, asynchronous = self._d(0), self._i(1) == 1
        if self.speed is not None and self.arm.motion is self.speed:
            self.arm.motion = None  # the stop takes over from a running speedl/speedj at its velocity
        self.speed = None
        self._stop_async(keep_velocity=True)
        if asynchronous:
            self.stop_type = 1
            self.arm.motion = self.async_move = StopL(self.arm, a)
            self._async_progress(0)
        else:
            self._block(cmd, (StopJ if self.stop_type == 0 else StopL)(self.arm, a))

    def _watchdog_expired(self) -> bool:
        var, freq, action, since = self.watchdog
        last = max(self.ctl.input_times.get(var, since), since)
        silent = time.monotonic() - last
        if silent <= 1.0 / freq or action == "ignore":
            return False
        why = f"RTDE watchdog: no update of {var} for {silent:.3f} s (min frequency {freq:g} Hz)"
        if action == "pause":
            self.watchdog = None  # it has acted; the paused program answers nothing until Play
            self.ctl.pause_program(f"by its {why}")
            return True
        if action != "stop":
            why += f"; action {action!r} is emulated as stop"
        self.ctl.stop_program(why, brake=True)  # the arm brakes from the velocity it had
        return True

    def _move(self, cmd: int, motion) -> None:
        self._stop_async()
        self.speed = None
        if self._i(1) == 1:
            self.arm.motion = self.async_move = motion
            self._async_progress(0)
        else:
            self._block(cmd, motion)

    def _path_move(self) -> PathMove:
        """exec_move_path: its set_tcp and set_payload run first (the program's own lines, before the movels), then the
        movels as one blended path from where the tool is."""
        body = self.move_path
        if isinstance(body, str):
            raise MotionError(f"move_path: {body}")
        waypoints = []
        for kind, v in body:
            if kind == "set_tcp":
                self.arm.set_tcp(v)
            elif kind == "set_payload":
                self.ctl.set_payload(v[0], v[1:4])
            else:
                waypoints.append(Waypoint(_T(v[:6]), v[7], v[6], v[8]))
        if not waypoints:
            raise MotionError("move_path: exec_move_path has no movel (ur_rtde injects the path when it uploads the program)")
        return PathMove(self.arm.tcp(), waypoints)

    def _speed(self, kind, target, a: float) -> None:
        if isinstance(self.speed, kind) and self.arm.motion is self.speed:
            self.speed.retarget(target, a)
        else:
            self._stop_async()
            self.speed = self.arm.motion = kind(self.arm, target, a)

    # ------------------------------------------------------------------------------ commands
    def _process(self, cmd: int) -> None:
        arm, ctl = self.arm, self.ctl
        if self.contact is not None and self.contact.holds_arm(arm) and (cmd in TRAJECTORIES or cmd in (15, 16, 33, 34)):
            raise MotionError(f"{NAMES.get(cmd, f'command {cmd}')}: another thread is controlling the robot's motion "
                              "(the contact thread's stop)")
        if ctl.teach_mode and cmd in TRAJECTORIES:
            raise MotionError(f"{NAMES.get(cmd, f'command {cmd}')}: the robot cannot follow a trajectory in teach mode "
                              "(freedrive): end_teach_mode() first")
        if cmd == 1:
            self._move(cmd, JointMove(arm.q, self._ds(0), self._d(6), self._d(7)))
        elif cmd == 2:
            q = arm.ik(_T(self._ds(0)))
            self._move(cmd, JointMove(arm.q, q, self._d(6), self._d(7)))
        elif cmd == 3:
            self._move(cmd, LinearMove(arm.tcp(), _T(self._ds(0)), self._d(6), self._d(7)))
        elif cmd == 4:
            self._move(cmd, LinearMove(arm.tcp(), arm.fk(self._ds(0)), self._d(6), self._d(7)))
        elif cmd == 9:
            self._speed(SpeedJ, self._ds(0), self._d(6))
        elif cmd == 10:
            self._speed(SpeedL, self._ds(0), self._d(6))
        elif cmd in (33, 34):
            self._stopl_stopj(cmd)
        elif cmd in (15, 16, 7):
            a = {7: 10.0}.get(cmd, self._d(0))
            self._stop_async()
            joint = cmd == 15 and isinstance(self.speed, SpeedJ)
            self.speed = None
            self._block(cmd, (StopJ if joint else StopL)(arm, a))
        elif cmd == 8:
            arm.ft_offset = arm.force + ctl.sensor_bias()  # zero what the sensor reads now (payload error, drift)
        elif cmd == 29:
            arm.set_tcp(self._ds(0))
        elif cmd == 31:
            ctl.protective_stop("protective_stop() called by the program")
        elif cmd in (36, 37, 47):
            steady = cmd != 47 or float(np.max(np.abs(arm.qd))) < 1e-4
            self._write_int(1, 1 if steady else 0)
        elif cmd == 38:
            self._write_doubles([0.0] * 6)
        elif cmd == 40:
            self._write_doubles(arm.tcp_offset)
        elif cmd == 43:
            self._write_doubles(_pose(arm.tcp()))
        elif cmd == 44:
            self._write_doubles(_pose(arm.fk(self._ds(0))))
        elif cmd in (30, 46):
            seed = self._ds(6) if cmd == 30 else None
            self._write_doubles(arm.ik(_T(self._ds(0)), seed))
        elif cmd == 45:
            self._move(cmd, self._path_move())
        elif cmd == 51:
            self._stop_async()
            self.speed = None
            self._block(cmd, UntilContact(arm, self._ds(0), self._d(12)))
        elif cmd == 25:
            self._write_int(1, arm.contact_steps())
        elif cmd in (62, 63, 64):
            self._contact_cmd(cmd)
        elif cmd == 26:
            self._write_doubles([ctl.dt])
        elif cmd == 27:
            self._write_doubles(arm.history(self._i(1)))
        elif cmd == 58:
            T = arm.tcp() @ np.linalg.inv(_T(arm.tcp_offset))
            self._write_doubles(_pose(T))
        elif cmd in (18, 19):
            ctl.set_teach_mode(cmd == 18, f"{NAMES[cmd]}() called by the program")
        elif cmd == 17:
            ctl.set_payload(self._d(0), self._ds(1, 3))  # mass, cog x y z (all zero: keep the current cog)
        elif cmd == 35:
            freq = self._d(0)
            if not (np.isfinite(freq) and freq > 0):
                raise MotionError(f"rtde_set_watchdog: min_frequency must be a positive number, got {freq}")
            self.watchdog = (self._watch_var, float(freq), self._watch_action, time.monotonic())
            log.debug("RTDE watchdog on %s: %g Hz, %s", self._watch_var, freq, self._watch_action)  # twice a descent
        elif cmd != STOP_SCRIPT:  # 255 ends the script in _done
            ctl.message(f"command {cmd} ({NAMES.get(cmd, 'unknown')}) is not emulated; signalled done")
