"""A dead host must not leave the arm pressing down, and the speed slider slows every motion: the real
ur_rtde client (the driver in a child process that is killed with SIGKILL mid-descent, or in this
process) against the UR emulator at real time (time scale 1: distances travelled in a silence are the
real ones). ur_rtde fixes the ports: these tests must not run in parallel with other emulator tests."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")

import drivers.ur as ur  # noqa: E402
from conftest import ROOT, emulator_fixtures, sim_ur_dict, write_config  # noqa: E402
from drivers.base import DriverError, StopReason  # noqa: E402
from drivers.ur import build_ur, descent_watchdog_hz  # noqa: E402
from kinematics import load_robot, pose_from_xyz_rpy  # noqa: E402
from sim_drivers.ur_emulator.arm import K_SOFT  # noqa: E402
from sim_drivers.ur_emulator.motion import PROGRAM_STOP_DECELERATION  # noqa: E402

BOX = {"name": "box1", "center": [0.45, -0.2], "size": [0.10, 0.10, 0.05]}
TOP = 0.05
LATENCY = 0.012  # s: emulator ticks (2 ms), RTDE packages (4 ms) and the watchdog's look once a tick
AIR_DROP = 0.05  # m under the start where the "air" child kills itself (the descent is at full speed there)

# The driver in a child process: connect, go above the box, descend; it kills itself (SIGKILL, no cleanup)
# in the cycle that sees the cup touch ("contact", the worst moment) or the tool pass AIR_DROP under the
# start ("air", at full speed); "speedl" is the old unbounded descent (one speedL, then the host dies).
CHILD = r"""
import os, signal, sys, time
import numpy as np
from cell.config import load_config
from drivers.ur import build_ur
from kinematics import pose_from_xyz_rpy

cfg_path, mode, x, y, z0, speed, travel, AIR_DROP = sys.argv[1], sys.argv[2], *map(float, sys.argv[3:])
cfg = load_config(cfg_path)
arm, gripper = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
arm.connect()
arm.move_to(pose_from_xyz_rpy([x, y, z0], [np.pi, 0.0, 0.0]), 0.5, 2.0)
receive = arm.connection.receive

class Kill:
    def has_seal(self):
        if mode == "contact" and np.linalg.norm(receive.getActualTCPForce()[:3]) > 0.5:
            os.kill(os.getpid(), signal.SIGKILL)
        if mode == "air" and receive.getActualTCPPose()[2] < z0 - AIR_DROP:
            os.kill(os.getpid(), signal.SIGKILL)
        return False

    def vacuum_level(self):
        return 0.0

print("DESCENDING", flush=True)
if mode == "speedl":
    arm.connection.control.speedL([0.0, 0.0, -speed, 0.0, 0.0, 0.0], 1.0, 0.0)
    time.sleep(0.3)
    os.kill(os.getpid(), signal.SIGKILL)
arm.descend_until_contact(speed, travel, 15.0, Kill())
print("DESCENT ENDED", flush=True)
"""


@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    d = sim_ur_dict(tmp_path_factory.mktemp("data"))
    return write_config(tmp_path_factory.mktemp("cfg"), d, "ur.yaml")


cfg, emu = emulator_fixtures(time_scale=1.0, extra=("--log-level", "info"))


@pytest.fixture()
def fresh(emu):
    emu.admin("set", holdoff=0.5, force_limit=150.0)
    emu.admin("reset", world={"floor_z": 0.0, "boxes": [BOX]})
    return emu


@pytest.fixture(scope="module")
def robot(cfg):
    return load_robot(cfg.robot.model, tool_offset=list(cfg.robot.tool_offset))


def lead_joint_speed(robot, xyz, v: float) -> float:
    """|qd| of the fastest joint while the tool descends at v through xyz (tool pointing down)."""
    q = robot.ik(pose_from_xyz_rpy(xyz, [np.pi, 0.0, 0.0]), np.asarray([2.8409, -1.6955, 1.9129, -1.7882, -1.5708, 1.2701]))
    qd = np.linalg.solve(robot.jacobian(q), np.array([0.0, 0.0, -v, 0.0, 0.0, 0.0]))
    return float(np.max(np.abs(qd)))


def bound(robot, xyz, v: float) -> float:
    """The documented overrun after the host's last kick: the watchdog's silence at v, the program stop's
    braking (leading joint at PROGRAM_STOP_DECELERATION), and the latency of ticks and packages."""
    brake = v * lead_joint_speed(robot, xyz, v) / PROGRAM_STOP_DECELERATION / 2
    return v / descent_watchdog_hz(v) + brake + v * LATENCY


def child(cfg_path, mode: str, x: float, y: float, z0: float, speed: float, travel: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(cfg_path), mode, *map(str, (x, y, z0, speed, travel, AIR_DROP))],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = p.stdout.readline()
    assert line.strip() == "DESCENDING", line + p.stdout.read()
    return p


def settle(emu, timeout: float = 5.0) -> dict:
    """The emulator's state once the arm stands still (no motion, or a protective stop)."""
    deadline = time.monotonic() + timeout
    while True:
        st = emu.admin("status")
        if st["motion"] is None and not st["program"]:
            return st
        assert time.monotonic() < deadline, f"the arm is still moving {timeout} s after the host died: {st}"
        time.sleep(0.01)


def test_a_host_killed_at_contact_leaves_the_arm_within_the_bound(fresh, cfg_path, cfg, robot):
    """The worst moment: the host dies in the cycle that sees the cup touch, before the force threshold
    stops it. The watchdog stops the program; the cup presses no deeper than the bound, the force stays
    under safety.max_force, no protective stop, never past the travel limit."""
    v, z0 = cfg.descent.speed, 0.15
    travel = z0 - 0.0 + cfg.gripper.compression  # the loop's probe: just under the floor
    p = child(cfg_path, "contact", 0.45, -0.2, z0, v, travel)
    assert p.wait(30) == -signal.SIGKILL
    st = settle(fresh)
    assert st["safety_mode"] == 1, f"the arm pressed on into a protective stop: {st['messages']}"
    assert any("RTDE watchdog" in m for m in st["messages"]), st["messages"]
    assert st["force"] <= cfg.safety.max_force
    assert st["tcp"][2] >= z0 - travel
    # The cup touched at the box's top; it went on for at most the bound past the kill's 0.5 N.
    assert st["press"] <= 0.5 / K_SOFT + bound(robot, [0.45, -0.2, TOP], v), st


def test_a_host_killed_in_the_air_stops_the_arm_within_the_bound(fresh, cfg_path, cfg, robot):
    v, z0 = cfg.descent.speed, 0.30
    travel = z0 + cfg.gripper.compression
    p = child(cfg_path, "air", 0.30, 0.0, z0, v, travel)
    assert p.wait(30) == -signal.SIGKILL
    st = settle(fresh)
    assert st["safety_mode"] == 1 and any("RTDE watchdog" in m for m in st["messages"]), st["messages"]
    z = z0 - AIR_DROP  # where the child last saw the tool (its reading is up to a package old: in LATENCY)
    assert z - st["tcp"][2] <= bound(robot, [0.30, 0.0, z], v), (z, st["tcp"])
    assert st["tcp"][2] > z0 - travel + 0.1  # the watchdog stopped it, long before the moveL's end


def test_the_emulator_keeps_a_speedl_running_when_the_host_dies(fresh, cfg_path, cfg):
    """The old descent (speedL watched from the host): nothing on the controller ends it, so the arm
    presses on into the box until the controller's own force limit stops it."""
    v, z0 = cfg.descent.speed, 0.15
    p = child(cfg_path, "speedl", 0.45, -0.2, z0, v, z0)
    assert p.wait(30) == -signal.SIGKILL
    deadline = time.monotonic() + 5.0
    while (st := fresh.admin("status"))["safety_mode"] != 3:
        assert time.monotonic() < deadline, f"the speedl stopped when the host died: {st}"
        time.sleep(0.01)
    assert any("exceeded the limit" in m for m in st["messages"]), st["messages"]


# ------------------------------------------------------------------------ in this process
@pytest.fixture(scope="module")
def arm(emu, cfg):
    emu.admin("reset")  # module-scoped, so set up before `fresh`: clear the last test's protective stop
    a, g = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    a.connect()
    g.connect()
    yield a, g
    g.close()
    a.close()


@pytest.fixture()
def ready(fresh, arm):
    a, g = arm
    a.connection.io.setSpeedSlider(1.0)
    if a.is_protective_stopped():
        a.recover()
    g.vacuum_off()
    fresh.admin("reset", world={"floor_z": 0.0, "boxes": [BOX]})
    time.sleep(0.02)
    yield a, g
    a.connection.io.setSpeedSlider(1.0)


def above(x, y, z):
    return pose_from_xyz_rpy([x, y, z], [np.pi, 0.0, 0.0])


def test_the_watchdog_stops_the_program_only_when_it_is_not_kicked(ready, emu):
    a, _ = ready
    a.move_to(above(0.45, 0.1, 0.25), 0.5, 2.0)  # the script runs
    c = a.connection
    ctl = c.control
    # 5 Hz, not the driver's 20: kicks 10 ms apart keep it fed with 190 ms to spare on a loaded host
    assert c.call("setWatchdog", ctl.setWatchdog, 5.0)  # through the driver's calls, which note its silences
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:  # kicked at 100 Hz: the program keeps running
        c.call("kickWatchdog", ctl.kickWatchdog)
        time.sleep(0.01)
    assert ctl.isProgramRunning()
    t0 = time.monotonic()
    while ctl.isProgramRunning():
        assert time.monotonic() - t0 < 2.0, "the watchdog did not stop the program"
        time.sleep(0.002)
    assert time.monotonic() - t0 < 0.2 + 0.3  # 1/5 s, plus RTDE packages and a loaded host's delays
    assert any("RTDE watchdog" in m for m in emu.admin("status")["messages"])
    a.move_to(above(0.45, 0.1, 0.2), 0.5, 2.0)  # its own silence stopped it: the next motion starts the script again


def test_a_descent_relaxes_the_watchdog_when_it_ends(ready, cfg):
    """A descent leaves the watchdog slow, so the host may idle between motions."""
    a, g = ready
    a.move_to(above(0.45, -0.2, 0.10), 0.5, 2.0)
    res = a.descend_until_contact(0.05, 0.2, 15.0, g)
    assert res.reason == StopReason.FORCE
    time.sleep(0.5)  # 10x the descent watchdog's period without a kick
    assert a.connection.control.isProgramRunning()


def test_the_driver_waits_out_moves_the_speed_slider_slows(ready):
    a, _ = ready
    r = a.connection.receive
    a.move_to(above(0.45, 0.15, 0.25), 0.5, 2.0)
    t0 = time.monotonic()
    a.move_to(above(0.45, 0.15, 0.05), 0.25, 1.0)
    full = time.monotonic() - t0
    a.move_to(above(0.45, 0.15, 0.25), 0.5, 2.0)
    a.connection.io.setSpeedSlider(0.3)
    time.sleep(0.05)
    assert r.getTargetSpeedFraction() == pytest.approx(0.3) and a.speed_scaling() == pytest.approx(0.3)
    t0 = time.monotonic()
    a.move_to(above(0.45, 0.15, 0.05), 0.25, 1.0)  # must not time out
    slow = time.monotonic() - t0
    assert slow > 2.5 * full, (slow, full)
    assert abs(a.tcp_pose()[2, 3] - 0.05) < 1e-3


def test_a_descent_at_30_percent_still_seals(ready, robot, cfg):
    """The descent's timeout counts scaled time: at 30 % it takes 1/0.3 as long and still ends on the seal
    (the old timeout of 1.5 x travel / speed + 1 s cut it short)."""
    a, g = ready
    a.move_to(above(0.45, -0.2, 0.10), 0.5, 2.0)
    a.connection.io.setSpeedSlider(0.3)
    time.sleep(0.05)
    g.vacuum_on()
    res = a.descend_until_contact(0.05, 0.06, 15.0, g)
    assert res.reason == StopReason.VACUUM_SEAL
    assert TOP - 2 * cfg.gripper.compression < robot.fk(res.q)[2, 3] < TOP


def test_a_slider_at_zero_is_a_clear_error_not_a_hang(ready):
    a, _ = ready
    a.move_to(above(0.45, 0.1, 0.25), 0.5, 2.0)
    q = a.joint_positions()
    a.connection.io.setSpeedSlider(0.0)
    time.sleep(0.05)
    for call in (lambda: a.move_to(above(0.45, 0.1, 0.15), 0.5, 2.0), lambda: a.move_joints(q + 0.1, 1.0, 1.0),
                 lambda: a.descend_until_contact(0.05, 0.2, 15.0)):
        t0 = time.monotonic()
        with pytest.raises(DriverError, match="speed slider is at 0 %"):
            call()
        assert time.monotonic() - t0 < 1.0
    np.testing.assert_allclose(a.joint_positions(), q, atol=1e-6)


def test_a_descent_stalled_by_the_slider_ends_with_a_timeout(ready, monkeypatch):
    """The slider drops to 0 mid-descent: the arm stands; after STALLED_S the descent ends with reason
    TIMEOUT (a result the loop stores), where the arm stood."""
    monkeypatch.setattr(ur, "STALLED_S", 0.5)
    a, g = ready
    a.move_to(above(0.45, -0.2, 0.20), 0.5, 2.0)
    io, receive = a.connection.io, a.connection.receive

    class SliderToZero:
        def has_seal(self):
            if receive.getActualTCPPose()[2] < 0.18 and receive.getTargetSpeedFraction() > 0:
                io.setSpeedSlider(0.0)
            return False

        def vacuum_level(self):
            return 0.0

    t0 = time.monotonic()
    res = a.descend_until_contact(0.05, 0.2, 15.0, SliderToZero())
    assert res.reason == StopReason.TIMEOUT and time.monotonic() - t0 < 3.0
    assert 0.02 < res.travel < 0.05 and abs(a.tcp_pose()[2, 3] - (0.20 - res.travel)) < 1e-3
