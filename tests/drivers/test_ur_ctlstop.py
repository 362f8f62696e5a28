"""The descent's stop on the controller (drivers/ur_script.py): the real ur_rtde client uploads ur_rtde's script with
the descent watch, and the UR emulator runs the watch it reads from that text. A host killed (SIGKILL) or frozen
(SIGSTOP) just before contact leaves the arm to the watch, which stops it on the force or on the seal; the idle
watchdog never stops an idle program; a stop that does not take is a DriverError. Real time (time scale 1), one
emulator at a time (ur_rtde fixes the ports)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")

from conftest import ROOT, emulator_fixtures, sim_ur_dict, write_config  # noqa: E402
from drivers import ur_script  # noqa: E402
from drivers.base import DriverError, StopReason  # noqa: E402
from drivers.ur import STOP_DECELERATION, build_ur  # noqa: E402
from kinematics import pose_from_xyz_rpy  # noqa: E402
from sim_drivers.ur_emulator import watch  # noqa: E402
from sim_drivers.ur_emulator.arm import K_HARD, K_SOFT  # noqa: E402

BOX = {"name": "box1", "center": [0.45, -0.2], "size": [0.10, 0.10, 0.05]}
TOP = 0.05

# The driver in a child process: go above the box, descend with the real gripper (its seal watched on the
# controller); in the cycle that first reads `at` N the host kills itself (SIGKILL) or freezes (SIGSTOP).
CHILD = r"""
import os, signal, sys
import numpy as np
from cell.config import load_config
from drivers.ur import build_ur
from kinematics import pose_from_xyz_rpy

cfg_path, how, vacuum, at, x, y, z0, speed, travel = sys.argv[1], sys.argv[2], sys.argv[3] == "1", *map(float, sys.argv[4:])
cfg = load_config(cfg_path)
arm, gripper = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
arm.connect()
arm.move_to(pose_from_xyz_rpy([x, y, z0], [np.pi, 0.0, 0.0]), 0.5, 2.0)
(gripper.vacuum_on if vacuum else gripper.vacuum_off)()
receive = arm.connection.receive
real = gripper.has_seal

def has_seal():
    if np.linalg.norm(receive.getActualTCPForce()[:3]) > at:
        print("SCRIPT", arm.connection._script_file, flush=True)
        os.kill(os.getpid(), signal.SIGKILL if how == "kill" else signal.SIGSTOP)
    return real()

gripper.has_seal = has_seal
print("DESCENDING", flush=True)
arm.descend_until_contact(speed, travel, cfg.descent.force_threshold, gripper)
print("DESCENT ENDED", flush=True)
"""


@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    d = sim_ur_dict(tmp_path_factory.mktemp("data"))
    return write_config(tmp_path_factory.mktemp("cfg"), d, "ur.yaml")


cfg, emu = emulator_fixtures(time_scale=1.0, extra=("--log-level", "info"))


@pytest.fixture()
def fresh(emu):
    emu.admin("set", holdoff=0.5, force_limit=150.0, vacuum_rise_s=0.15)
    emu.admin("reset", world={"floor_z": 0.0, "boxes": [BOX]})
    return emu


def run_child(cfg_path, how: str, vacuum: bool, at: float, speed: float, z0: float = 0.15):
    travel = z0 + 0.01
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(cfg_path), how, "1" if vacuum else "0",
                          *map(str, (at, 0.45, -0.2, z0, speed, travel))],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = p.stdout.readline()
    assert line.strip() == "DESCENDING", line + p.stdout.read()
    return p


def settle(emu, timeout: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout
    while (st := emu.admin("status"))["motion"] is not None:
        assert time.monotonic() < deadline, f"the arm is still moving {timeout} s after the host went: {st}"
        time.sleep(0.01)
    return st


def wait_dead_or_frozen(p, how: str) -> None:
    if how == "kill":
        assert p.wait(30) == -signal.SIGKILL
        return
    deadline = time.monotonic() + 30
    while not open(f"/proc/{p.pid}/stat").read().split(") ", 1)[1].startswith("T"):
        assert p.poll() is None and time.monotonic() < deadline, "the host did not freeze"
        time.sleep(0.01)


def press_at(force: float, compression: float) -> float:
    """How far the emulator's cup is pressed when it pushes back with `force` (bellows, then what is under it)."""
    return force / K_SOFT if force <= K_SOFT * compression else compression + (force - K_SOFT * compression) / K_HARD


def dead_host(fresh, cfg_path, how: str, vacuum: bool, at: float, speed: float) -> dict:
    """The emulator's state once the arm stands after the child host died (or froze) on reading `at` N."""
    p = run_child(cfg_path, how, vacuum, at, speed)
    try:
        wait_dead_or_frozen(p, how)
        st = settle(fresh)
        if how == "kill":  # the control script it wrote goes with its control child, which outlives it a moment
            script = p.stdout.readline().split(" ", 1)[1].strip()
            deadline = time.monotonic() + 10.0
            while os.path.exists(script):
                assert time.monotonic() < deadline, f"{script} outlived the killed host by 10 s"
                time.sleep(0.05)
        return st
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(30)


def braking(v: float) -> float:
    """The watch's stopj from v over the bins (the wrist leads at ~3 rad/s per m/s) plus 3 ticks of detection."""
    return v * (3.0 * v / STOP_DECELERATION) / 2 + 3 * 0.002 * v


@pytest.mark.parametrize("how", ["kill", "freeze"])
def test_a_host_dead_at_the_touch_is_stopped_by_the_controllers_force_watch(fresh, cfg_path, cfg, how):
    """The host dies (or freezes) once the cup reads 3 N, at the fastest probing speed: the watchdog's silence
    alone let the cup press on 5 mm and brake into the box (measured: 9.8 mm, 120 N). The controller's watch stops
    it at the threshold: one stopj's braking past it, within the cup's compression, under safety.max_force."""
    v = cfg.safety.max_descent_speed
    st = dead_host(fresh, cfg_path, how, False, 3.0, v)  # 3 N: clear of the force noise (0.5 N per axis)
    assert any("descent watch: stopped on the force" in m for m in st["messages"]), st["messages"]
    assert st["safety_mode"] == 1, st["messages"]
    assert st["peak_force"] <= cfg.safety.max_force, st
    overrun = st["press"] - press_at(cfg.descent.force_threshold, cfg.gripper.compression)
    assert overrun <= braking(v) + 0.5e-3, (overrun, st)  # 0.5 mm: the force noise on a 20 N/mm box
    assert overrun <= cfg.gripper.compression


def test_a_host_dead_as_the_descent_starts_is_stopped_in_the_air_by_the_watchdog(fresh, cfg_path, cfg):
    """The second bound: a host that dies in the descent's first cycle leaves the arm to the RTDE watchdog, which
    stops the program long before the cup reaches the box (this held before the watch, and still does)."""
    st = dead_host(fresh, cfg_path, "kill", False, -1.0, cfg.safety.max_descent_speed)
    assert any("RTDE watchdog" in m for m in st["messages"]), st["messages"]
    assert st["peak_force"] == 0.0 and st["tcp"][2] > TOP + 0.05, st


def test_a_host_frozen_over_a_seal_is_stopped_by_the_controllers_seal_watch(fresh, cfg_path, cfg):
    """With the vacuum on and a quick seal, a host frozen once the cup is half pressed: the watch stops on the
    seal input, before the force threshold (the watchdog alone let it press on: measured 5.4 mm, 33 N)."""
    fresh.admin("set", vacuum_rise_s=0.02)
    st = dead_host(fresh, cfg_path, "freeze", True, K_SOFT * cfg.gripper.compression / 2, cfg.descent.speed)
    assert any("descent watch: stopped on the seal" in m for m in st["messages"]), st["messages"]
    assert st["press"] < press_at(cfg.descent.force_threshold, cfg.gripper.compression), st
    assert st["peak_force"] < cfg.descent.force_threshold


# ------------------------------------------------------------------------ in this process
@pytest.fixture(scope="module")
def arm(emu, cfg):
    emu.admin("reset")
    a, g = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    a.connect()
    g.connect()
    yield a, g
    g.close()
    a.close()


@pytest.fixture()
def ready(fresh, arm):
    a, g = arm
    if a.is_protective_stopped():
        a.recover()
    g.vacuum_off()
    fresh.admin("reset", world={"floor_z": 0.0, "boxes": [BOX]})
    time.sleep(0.02)
    return a, g


def above(x, y, z):
    return pose_from_xyz_rpy([x, y, z], [np.pi, 0.0, 0.0])


def test_a_live_hosts_descent_is_stopped_by_the_controller_and_checked_by_the_host(ready, emu, cfg):
    a, g = ready
    a.move_to(above(0.45, -0.2, 0.10), 0.5, 2.0)
    res = a.descend_until_contact(cfg.descent.speed, 0.2, cfg.descent.force_threshold, g)
    assert res.reason == StopReason.FORCE and a.stopped_by == "controller"
    assert any("descent watch: stopped on the force" in m for m in emu.admin("status")["messages"])
    assert np.max(np.abs(a.joint_speeds())) < 1e-3


def test_the_idle_watchdog_does_not_stop_an_idle_program(ready, emu, cfg):
    """After a descent the watchdog allows a day between commands (it was 100 s: a long inference or capture
    tripped it)."""
    a, g = ready
    a.move_to(above(0.45, -0.2, 0.10), 0.5, 2.0)
    a.descend_until_contact(cfg.descent.speed, 0.2, cfg.descent.force_threshold, g)
    st = emu.admin("status")
    assert st["watchdog_hz"] is not None and 1.0 / st["watchdog_hz"] >= 86400.0, st["watchdog_hz"]
    time.sleep(1.0)
    assert a.connection.control.isProgramRunning()


def test_a_stop_that_does_not_take_is_a_driver_error(ready, monkeypatch, cfg):
    """The host reads a seal the controller does not watch (a gripper not wired to it) and its stopJ is lost:
    the arm goes on, and the descent says so instead of returning a contact."""
    a, _ = ready
    a.move_to(above(0.45, 0.1, 0.20), 0.5, 2.0)
    receive = a.connection.receive

    class SealAt18cm:
        def has_seal(self):
            return receive.getActualTCPPose()[2] < 0.18

        def vacuum_level(self):
            return 1.0

    monkeypatch.setattr(type(a), "_stop", lambda self, decel: True)  # sent, and nothing happened
    with pytest.raises(DriverError, match="still moves after the host's stopJ"):
        a.descend_until_contact(cfg.descent.speed, 0.1, cfg.descent.force_threshold, SealAt18cm())
    monkeypatch.undo()
    a.connection.control.stopJ(2.0)


def test_the_emulator_reads_the_watch_from_the_text_and_refuses_one_it_does_not_know():
    base = ur_script.ur_rtde_script(5, 11)
    text = ur_script.control_script(base, 12.5, ur_script.seal_condition(False, 3, True), 30.0)
    w = watch.parse(text)
    assert (w.threshold, w.seal, w.stop, w.deceleration) == (12.5, ("standard", 3, False), "stopj", 30.0)
    assert (w.state_reg, w.starts_reg) == (ur_script.WATCH_STATE_REG, ur_script.WATCH_STARTS_REG)
    analog = watch.parse(ur_script.control_script(base, 9.0, ur_script.analog_seal_condition(1, 6.0), 25.0))
    assert analog.seal == ("analog", 1, 6.0)
    assert watch.parse("def rtde_control():\n" + base + "end\n") is None  # ur_rtde's own contact_thread
    odd = text.replace("stop_async_move()\n        stopj(30.0)", "stopj(30.0)")
    assert isinstance(watch.parse(odd), str)

    from sim_drivers.ur_emulator.arm import EmulatedArm
    from sim_drivers.ur_emulator.controller import Controller

    ctl = Controller(EmulatedArm())
    ctl.load_program(odd)
    assert ctl.program is None and "refused" in ctl.messages[-1], ctl.messages
    ctl.load_program(text)
    assert ctl.program is not None and ctl.program.watch.threshold == 12.5



def test_a_watchdog_with_the_pause_action_pauses_the_program_and_stop_stops_it():
    """The URScript manual's actions: "pause" pauses the program (the arm brakes, the safety mode stays NORMAL),
    "stop" ends it; neither is a protective stop."""
    from sim_drivers.ur_emulator.arm import EmulatedArm
    from sim_drivers.ur_emulator.controller import Controller
    from sim_drivers.ur_emulator.script import PROGRAM_START_S

    base = "def rtde_control():\n" + ur_script.ur_rtde_script(5, 11) + "end\n"
    for action in ("pause", "stop"):
        ctl = Controller(EmulatedArm())
        ctl.load_program(base.replace('"input_int_register_0", watchdog_min_frequency, "stop"',
                                      f'"input_int_register_0", watchdog_min_frequency, "{action}"'))
        ctl.inputs["input_int_register_0"], ctl.inputs["input_double_register_0"] = 35, 50.0  # setWatchdog(50)
        time.sleep(PROGRAM_START_S)  # the program reads its first command once it has compiled
        ctl.step(0.002)
        assert ctl.program.watchdog[1:3] == (50.0, action)
        time.sleep(0.03)  # past 1/50 s without an input package
        ctl.step(0.002)
        assert ctl.safety_mode == 1
        if action == "pause":
            assert ctl.program is not None and ctl.paused and "paused by its RTDE watchdog" in ctl.messages[-1]
        else:
            assert ctl.program is None and "RTDE watchdog" in ctl.messages[-1]
