"""The UR emulator as strict as a controller about programs and state, and the driver's and `cell arm`'s
answers, through the real ur_rtde client: a program starts with the installation's TCP and payload, local
mode, power off / brakes / e-stop, the robot model and RTDE registers a fieldbus holds. One emulator process
for the module (ur_rtde fixes the ports: not in parallel with other emulator tests); each test puts the
controller back as it found it."""

import os
import pty
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("rtde_control")

import rtde_control  # noqa: E402

from cell.config import load_config  # noqa: E402
from conftest import ROOT, emulator_fixtures, sim_ur_dict  # noqa: E402
from drivers.base import Disconnected, DriverError, ProtectiveStop  # noqa: E402
from drivers.ur import URArm, build_ur  # noqa: E402
from drivers.ur_connection import ArmNotReady, ModelMismatch, RegistersInUse, RemoteControlOff, ToolMismatch  # noqa: E402
from kinematics import load_robot, pose_from_xyz_rpy  # noqa: E402

CELL = [sys.executable, "-m", "cell.cli"]
HOLDOFF = 0.5
G = 9.81
NORMAL = {"installation_tcp": [0.0] * 6, "installation_payload_kg": 0.0, "remote_control": True, "robot_model": "UR5",
          "fieldbus_registers": False, "estop": False, "robot_mode": "RUNNING"}


def write_cfg(path: Path, **arm) -> Path:
    d = sim_ur_dict(path.parent / "data", protective_stop_holdoff_s=HOLDOFF, connect_retries=2, **arm)
    path.write_text(yaml.safe_dump(d))
    return path


@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    return write_cfg(tmp_path_factory.mktemp("cfg") / "ur.yaml")


# The default installation: TCP at the flange, no payload, while the config's 0.4 kg tool hangs on it. Exact
# force readings: the payload's few newtons are what these tests look at, and the F/T noise and drift (on by
# default) would blur them; tests/drivers/test_ur_driver.py checks the noisy reading.
cfg, emu = emulator_fixtures(time_scale=2.0, settings={"force_noise_n": 0.0, "force_drift_n": 0.0, "clear_force_bias": True})


@pytest.fixture(autouse=True)
def normal(emu):
    emu.admin("set", holdoff=HOLDOFF)
    emu.admin("set_controller", **NORMAL)
    emu.admin("reset")
    yield
    emu.admin("set_controller", **NORMAL)


@pytest.fixture(scope="module")
def robot(cfg):
    return load_robot(cfg.robot.model, tool_offset=list(cfg.robot.tool_offset))


def above(x, y, z):
    return pose_from_xyz_rpy([x, y, z], [np.pi, 0.0, 0.0])


def cell(*args, timeout=60, **kw):
    return subprocess.run(CELL + list(args), capture_output=True, text=True, timeout=timeout, cwd=ROOT, **kw)


# ------------------------------------------------------------------------- item 1: TCP and payload
def test_every_program_starts_with_the_installations_tool_settings(emu, cfg):
    """The emulator alone, through the raw client: the TCP and payload a program set are gone when the
    next program starts, and a payload the program leaves out shows on the force reading."""
    inst = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]
    emu.admin("set_controller", installation_tcp=inst, installation_payload_kg=0.1)
    ctl = rtde_control.RTDEControlInterface("127.0.0.1", 250.0)
    try:
        assert ctl.getTCPOffset() == pytest.approx(inst)
        st = emu.admin("status")
        assert st["payload"] == pytest.approx(0.1) and st["tool_mass"] == pytest.approx(cfg.arm.payload_kg)
        ctl.setTcp([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
        ctl.setPayload(0.4, [0.0, 0.0, 0.06])
        assert ctl.getTCPOffset() == pytest.approx([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
        st = emu.admin("status")
        assert st["payload"] == pytest.approx(0.4) and st["payload_cog"] == pytest.approx([0.0, 0.0, 0.06])
        assert st["tcp_offset"] == pytest.approx([0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
        ctl.reuploadScript()
        deadline = time.monotonic() + 5
        while not ctl.isProgramRunning() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ctl.getTCPOffset() == pytest.approx(inst)  # the new program has the installation's TCP
        assert emu.admin("status")["payload"] == pytest.approx(0.1)
    finally:
        ctl.stopScript()
        ctl.disconnect()


def test_the_payload_changes_the_force_reading(emu, cfg):
    import rtde_receive

    rcv = rtde_receive.RTDEReceiveInterface("127.0.0.1", 250.0)
    try:
        time.sleep(0.05)
        # installation payload 0 while 0.4 kg hangs on the flange: gravity on it reads as a downward force
        assert rcv.getActualTCPForce()[2] == pytest.approx(-cfg.arm.payload_kg * G, abs=1e-6)
        arm, gripper = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
        arm.connect()
        try:
            time.sleep(0.05)
            assert np.abs(rcv.getActualTCPForce()).max() < 1e-9  # the driver set the payload of its config
            assert rcv.getPayload() == pytest.approx(cfg.arm.payload_kg)
        finally:
            arm.close()
    finally:
        rcv.disconnect()


def test_the_tool_settings_are_set_again_after_a_protective_stop(emu, cfg, robot):
    """The issue's case: recover() re-uploads the script and the new program has the installation's TCP;
    the next motion must still put the tooltip (FK of the joints with robot.tool_offset) on its target."""
    arm, gripper = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    arm.connect()
    try:
        target = above(0.40, -0.15, 0.25)
        arm.move_to(target, 0.5, 2.0)
        np.testing.assert_allclose(robot.fk(arm.joint_positions())[:3, 3], target[:3, 3], atol=1e-4)
        emu.admin("protective_stop")
        time.sleep(0.05)
        arm.recover()
        st = emu.admin("status")
        assert st["tcp_offset"] == pytest.approx(list(cfg.robot.tool_offset))
        assert st["payload"] == pytest.approx(cfg.arm.payload_kg)
        target = above(0.45, -0.2, 0.20)
        arm.move_to(target, 0.5, 2.0)
        np.testing.assert_allclose(robot.fk(arm.joint_positions())[:3, 3], target[:3, 3], atol=1e-4)
        np.testing.assert_allclose(arm.tcp_pose()[:3, 3], target[:3, 3], atol=1e-4)
        assert abs(arm.tcp_force()[2]) < 1e-6  # payload set again: no gravity error on the reading
    finally:
        arm.close()


def test_a_restart_the_driver_did_not_see_gets_the_tool_set_again(emu, cfg, robot):
    """ur_rtde re-uploads its script by itself when it reconnects: the next motion finds the installation's
    TCP, sets its own again and lands where it should."""
    arm, _ = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    arm.connect()
    try:
        ctl = arm.connection.control
        assert ctl.reuploadScript()  # behind the driver's back
        deadline = time.monotonic() + 5
        while not ctl.isProgramRunning() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.admin("status")["tcp_offset"] == pytest.approx([0.0] * 6)
        target = above(0.42, -0.12, 0.24)
        arm.move_to(target, 0.5, 2.0)
        np.testing.assert_allclose(robot.fk(arm.joint_positions())[:3, 3], target[:3, 3], atol=1e-4)
        st = emu.admin("status")
        assert st["tcp_offset"] == pytest.approx(list(cfg.robot.tool_offset)) and st["payload"] == pytest.approx(0.4)
    finally:
        arm.close()


def test_motion_is_refused_when_the_tcp_is_not_ours(emu, cfg):
    arm, _ = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    arm.connect()
    try:
        q0 = arm.joint_positions()
        arm.connection.control.setTcp([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])  # someone else changed it
        with pytest.raises(ToolMismatch, match=r"TCP .*0\.1000.* is not robot.tool_offset .*0\.1500"):
            arm.move_joints(q0 + 0.05, 1.0, 2.0)
        np.testing.assert_array_equal(arm.joint_positions(), q0)
    finally:
        arm.close()


def test_arm_check_fails_when_the_installation_tcp_is_not_the_tool_offset(emu, cfg_path, cfg):
    out = cell("arm", "check", "--config", str(cfg_path))
    assert out.returncode == 1, out.stdout + out.stderr
    assert "installation's TCP [+0.0000, +0.0000, +0.0000" in out.stderr and "robot.tool_offset" in out.stderr
    assert "Traceback" not in out.stderr
    emu.admin("set_controller", installation_tcp=list(cfg.robot.tool_offset))
    out = cell("arm", "check", "--config", str(cfg_path))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "installation TCP (getTCPOffset of a fresh program): [+0.0000, +0.0000, +0.1500" in out.stdout
    st = emu.admin("status")
    assert not st["program"] and st["motion"] is None  # the probe's script is stopped again


@pytest.mark.parametrize("state,words", [
    ({"remote_control": False}, "enable remote control on the teach pendant"),
    ({"robot_mode": "POWER_OFF"}, "the arm is powered off"),
])
def test_arm_check_fails_on_what_keeps_the_arm_from_running(emu, cfg_path, cfg, state, words):
    emu.admin("set_controller", installation_tcp=list(cfg.robot.tool_offset), **state)
    out = cell("arm", "check", "--config", str(cfg_path))
    assert out.returncode == 1 and words in out.stderr and "Traceback" not in out.stderr
    assert "joint positions (rad)" in out.stdout  # the state is printed first
    assert not emu.admin("status")["program"]


# ------------------------------------------------------------------------------ item 2: local mode
def test_local_mode_refuses_every_remote_action(emu):
    emu.admin("set_controller", remote_control=False)
    # ur_rtde 1.6 asks `is in remote control` only for hosts other than localhost / 127.0.0.1 (its URSim CI
    # exemption), so here it uploads its script; the controller drops it and the client times out.
    with pytest.raises(RuntimeError, match="Failed to start control script"):
        rtde_control.RTDEControlInterface("127.0.0.1", 250.0)
    with socket.create_connection(("127.0.0.1", 30003), timeout=5) as s:  # a program sent anyway is dropped
        s.sendall(b"def rtde_control():\n  rtde_cmd()\n  signal_ready()\nend\n")
        time.sleep(0.2)
    st = emu.admin("status")
    assert not st["program"] and "local control" in " ".join(st["messages"])
    with socket.create_connection(("127.0.0.1", 29999), timeout=5) as s:
        f = s.makefile("rw")
        f.readline()
        for cmd, reply in (("is in remote control", "false"), ("power off", "Command is not allowed"),
                           ("robotmode", "Robotmode: RUNNING")):
            f.write(cmd + "\n")
            f.flush()
            assert f.readline().startswith(reply), cmd


def test_local_mode_is_one_clear_error_without_retries(emu, cfg):
    emu.admin("set_controller", remote_control=False)
    arm = URArm.from_config(cfg.arm, cfg.robot.tool_offset)
    t = time.monotonic()
    with pytest.raises(RemoteControlOff, match="enable remote control on the teach pendant") as err:
        arm.connect()
    assert time.monotonic() - t < 3.0 and not isinstance(err.value, Disconnected)
    assert "\n" not in str(err.value)
    # connected first, then the pendant switches to local: recover says so instead of retrying the unlock
    emu.admin("set_controller", remote_control=True)
    arm.connect()
    try:
        emu.admin("protective_stop")
        emu.admin("set_controller", remote_control=False)
        time.sleep(0.05)
        t = time.monotonic()
        with pytest.raises(RemoteControlOff, match="teach pendant"):
            arm.recover()
        assert time.monotonic() - t < 2.0
    finally:
        arm.close()


# -------------------------------------------------------------------------- item 3: power and e-stop
@pytest.mark.parametrize("state,words", [
    ({"robot_mode": "POWER_OFF"}, "powered off .*cell arm power-on"),
    ({"robot_mode": "IDLE"}, "brakes are engaged"),
    ({"estop": True}, "emergency-stopped .*release the e-stop button"),
])
def test_an_arm_that_cannot_run_is_a_clear_error(emu, cfg, state, words):
    emu.admin("set_controller", **state)
    arm = URArm.from_config(cfg.arm, cfg.robot.tool_offset)
    t = time.monotonic()
    with pytest.raises(ArmNotReady, match=words):
        arm.connect()
    assert time.monotonic() - t < 3.0


def test_an_estop_while_connected_stops_motion_with_its_own_message(emu, cfg):
    arm, _ = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    arm.connect()
    try:
        emu.admin("set_controller", estop=True)
        time.sleep(0.05)
        assert emu.admin("status")["robot_mode"] == 3  # the e-stop cut the arm's power
        with pytest.raises(ArmNotReady, match="emergency-stopped"):
            arm.move_joints(arm.joint_positions() + 0.05, 1.0, 2.0)
        with pytest.raises(ArmNotReady, match="emergency-stopped"):
            arm.recover()
    finally:
        arm.close()


def test_power_on_takes_time_on_the_dashboard(emu):
    emu.admin("set_controller", robot_mode="POWER_OFF")
    with socket.create_connection(("127.0.0.1", 29999), timeout=5) as s:
        f = s.makefile("rw")
        f.readline()

        def ask(cmd):
            f.write(cmd + "\n")
            f.flush()
            return f.readline().strip()

        assert ask("brake release") == "Brake releasing" and ask("robotmode") == "Robotmode: POWER_OFF"
        assert ask("power on") == "Powering on" and ask("robotmode") == "Robotmode: POWER_ON"
        deadline = time.monotonic() + 5
        while ask("robotmode") != "Robotmode: IDLE":
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert ask("brake release") == "Brake releasing"
        while ask("robotmode") != "Robotmode: RUNNING":
            assert time.monotonic() < deadline
            time.sleep(0.02)


def test_power_on_command_needs_a_confirmation(emu, cfg_path):
    emu.admin("set_controller", robot_mode="POWER_OFF")
    out = cell("arm", "power-on", "--config", str(cfg_path), stdin=subprocess.DEVNULL)
    assert out.returncode == 2 and "no terminal to confirm on" in out.stderr and "--yes" in out.stderr
    assert emu.admin("status")["robot_mode"] == 3
    for answer, rc, mode in ((b"no\n", 1, 3), (b"yes\n", 0, 7)):  # a person at a terminal (a pty)
        master, slave = pty.openpty()
        try:
            proc = subprocess.Popen(CELL + ["arm", "power-on", "--config", str(cfg_path)], stdin=slave,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
            os.write(master, answer)
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            os.close(master)
            os.close(slave)
        assert proc.returncode == rc, stdout.decode() + stderr.decode()
        assert b"release its brakes?" in stdout
        assert emu.admin("status")["robot_mode"] == mode


def test_power_on_with_yes_says_what_stops_it(emu, cfg_path):
    emu.admin("set_controller", estop=True)
    out = cell("arm", "power-on", "--config", str(cfg_path), "--yes")
    assert out.returncode == 1 and "release the e-stop button" in out.stderr and "Traceback" not in out.stderr
    emu.admin("set_controller", estop=False)
    emu.admin("set_controller", remote_control=False)
    out = cell("arm", "power-on", "--config", str(cfg_path), "--yes")
    assert out.returncode == 1 and "enable remote control on the teach pendant" in out.stderr
    assert emu.admin("status")["robot_mode"] == 3
    emu.admin("set_controller", remote_control=True)
    out = cell("arm", "power-on", "--config", str(cfg_path), "--yes")
    assert out.returncode == 0, out.stderr
    assert "power on, brake release" in out.stdout and emu.admin("status")["robot_mode"] == 7


# ------------------------------------------------------------------------------- item 4: the model
def test_the_robot_model_must_match(emu, cfg, cfg_path):
    emu.admin("set_controller", robot_model="UR10", installation_tcp=list(cfg.robot.tool_offset))
    arm = URArm.from_config(cfg.arm, cfg.robot.tool_offset, robot_model=cfg.robot.model)
    with pytest.raises(ModelMismatch, match=r"robot.model is ur5e \(UR5, e-Series\) .* reports UR10"):
        arm.connect()
    out = cell("arm", "check", "--config", str(cfg_path))
    assert out.returncode == 1 and "reports UR10" in out.stderr
    emu.admin("set_controller", robot_model="UR5")
    out = cell("arm", "check", "--config", str(cfg_path))
    assert out.returncode == 0, out.stderr
    assert "robot model: UR5 (robot.model ur5e)" in out.stdout


# ---------------------------------------------------------------------- item 5: fieldbus registers
def test_a_fieldbus_on_the_lower_registers_names_the_option(emu, cfg, tmp_path):
    emu.admin("set_controller", fieldbus_registers=True)
    arm = URArm.from_config(cfg.arm, cfg.robot.tool_offset)
    t = time.monotonic()
    with pytest.raises(RegistersInUse, match="set arm.use_upper_range_registers: true"):
        arm.connect()
    assert time.monotonic() - t < 3.0
    upper = load_config(write_cfg(tmp_path / "upper.yaml", use_upper_range_registers=True))
    arm, gripper = build_ur(upper.arm, upper.gripper, upper.robot.tool_offset)
    arm.connect()
    gripper.connect()
    try:
        target = above(0.40, -0.1, 0.26)
        arm.move_to(target, 0.5, 2.0)
        np.testing.assert_allclose(arm.tcp_pose()[:3, 3], target[:3, 3], atol=1e-4)
        gripper.vacuum_on()
        assert emu.admin("status")["valve"] is True
        gripper.vacuum_off()
    finally:
        gripper.close()
        arm.close()


def test_driver_errors_are_driver_errors():
    for cls in (RemoteControlOff, ArmNotReady, RegistersInUse, ToolMismatch, ModelMismatch):
        assert issubclass(cls, DriverError) and not issubclass(cls, (Disconnected, ProtectiveStop))
