"""URArm and URGripper through the real ur_rtde client against the UR controller emulator (a separate
process on loopback; ur_rtde fixes the ports, so these tests must not run in parallel with other
emulator tests). The emulator's world is a floor plus boxes set over its admin port."""

import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")

from conftest import connected_ur, emulator_fixtures, sim_ur_dict, write_config  # noqa: E402
from drivers.base import Disconnected, ProtectiveStop, SafetyViolation, StopReason  # noqa: E402
from drivers.ur import URArm  # noqa: E402
from drivers.ur_gripper import URGripper  # noqa: E402
from kinematics import load_robot, pose_from_xyz_rpy  # noqa: E402
from sim_drivers.ur_emulator.controller import FORCE_NOISE_N  # noqa: E402

HOLDOFF = 0.5
BOX = {"name": "box1", "center": [0.45, -0.2], "size": [0.10, 0.10, 0.05]}
TOP = 0.05  # the box's top face (the pick bin's floor is at z = 0)


@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    d = sim_ur_dict(tmp_path_factory.mktemp("data"), protective_stop_holdoff_s=HOLDOFF)
    d["gripper"]["vacuum_analog_input"] = 0  # the emulator drives both the vacuum switch and the sensor
    d["gripper"]["seal_latency_s"] = 0.0  # labels of the cycle that saw the seal; back-dating: test_ur_vacuum.py
    return write_config(tmp_path_factory.mktemp("cfg"), d, "ur.yaml")


# Twice real time: motions take half as long; the driver samples at 250 Hz, so a descent at 0.05 m/s
# still moves only 0.4 mm between samples. The hold-off is wall-clock time.
cfg, emu = emulator_fixtures(time_scale=2.0)


@pytest.fixture(scope="module")
def ur(emu, cfg):
    yield from connected_ur(cfg)


@pytest.fixture(autouse=True)
def fresh(emu, ur):
    """Each test starts at home, nothing stopped, valve closed, the box back in the pick bin."""
    # A fast vacuum (10 ms to the switch): these tests are of the driver's seal stop; the rise time the loop
    # waits out (sim.vacuum_rise_s, 150 ms) is tests/drivers/test_ur_vacuum.py's.
    emu.admin("set", holdoff=HOLDOFF, force_limit=150.0, vacuum_rise_s=0.01, receive_lag_s=0.0)
    arm, gripper = ur
    if arm.is_protective_stopped():
        arm.recover()
    gripper.vacuum_off()
    emu.admin("reset", world={"floor_z": 0.0, "boxes": [BOX]})
    time.sleep(0.02)  # a few RTDE packages: the driver sees the reset


@pytest.fixture(scope="module")
def robot(cfg):
    return load_robot(cfg.robot.model, tool_offset=list(cfg.robot.tool_offset))


def above(x, y, z):
    return pose_from_xyz_rpy([x, y, z], [np.pi, 0.0, 0.0])


def test_connect_reads_the_state(ur, cfg, robot, emu):
    arm, gripper = ur
    q = arm.joint_positions()
    np.testing.assert_allclose(q, cfg.arm.home_q, atol=1e-9)
    np.testing.assert_allclose(arm.tcp_pose(), robot.fk(q), atol=1e-6)  # the driver set the controller's TCP
    assert emu.admin("status")["tcp_offset"] == list(cfg.robot.tool_offset)
    assert not arm.is_protective_stopped() and arm.safety_mode() == "NORMAL"
    assert np.linalg.norm(arm.tcp_force()) < 3.0  # a wrist F/T reading: noise (0.5 N per axis) and drift
    assert gripper.vacuum_level() == 0.0 and not gripper.has_seal()


def test_each_move_reaches_its_target(ur, robot):
    arm, _ = ur
    target = pose_from_xyz_rpy([0.40, 0.10, 0.28], [np.pi, 0.0, 0.4])
    arm.move_to(target, 0.5, 2.0)
    T = arm.tcp_pose()
    assert np.linalg.norm(T[:3, 3] - target[:3, 3]) < 1e-4
    assert np.max(np.abs(T[:3, :3] - target[:3, :3])) < 1e-4
    q = arm.joint_positions() + [0.15, -0.1, 0.1, 0.05, 0.0, -0.3]
    arm.move_joints(q, 1.0, 2.0)
    np.testing.assert_allclose(arm.joint_positions(), q, atol=1e-4)
    np.testing.assert_allclose(arm.tcp_pose(), robot.fk(arm.joint_positions()), atol=1e-6)


def test_non_finite_or_non_rigid_targets_are_refused_before_anything_moves(ur, emu):
    arm, _ = ur
    q0 = arm.joint_positions()
    bad = above(0.45, 0.0, 0.3)
    bad[1, 3] = np.nan
    with pytest.raises(SafetyViolation, match="finite"):
        arm.move_to(bad, 0.5, 1.0)
    with pytest.raises(SafetyViolation, match="rigid"):
        arm.move_to(np.diag([1.0, 2.0, 1.0, 1.0]), 0.5, 1.0)
    with pytest.raises(SafetyViolation, match="finite"):
        arm.move_joints(np.full(6, np.inf), 1.0, 1.0)
    with pytest.raises(SafetyViolation, match="speed"):
        arm.descend_until_contact(float("nan"), 0.1, 10.0)
    np.testing.assert_array_equal(arm.joint_positions(), q0)
    assert emu.admin("status")["motion"] is None


def test_a_descent_sealed_on_the_box_gives_its_contact_by_its_joint_angles(ur, robot, emu, cfg):
    arm, gripper = ur
    arm.move_to(above(0.45, -0.2, 0.15), 0.5, 2.0)
    gripper.vacuum_on()
    res = arm.descend_until_contact(0.05, 0.2, 15.0, gripper)
    assert res.reason == StopReason.VACUUM_SEAL and gripper.has_seal()
    z = robot.fk(res.q)[2, 3]  # the label: FK of the joint angles read when the seal was seen
    assert TOP - 2 * cfg.gripper.compression < z < TOP - 0.5 * cfg.gripper.compression
    np.testing.assert_allclose(res.tcp_pose, robot.fk(res.q), atol=2e-4)
    assert res.travel == pytest.approx(0.15 - z, abs=2e-4)
    assert res.vacuum >= cfg.gripper.seal_threshold and 0 < res.force < 15.0
    assert abs(arm.tcp_pose()[2, 3] - z) < 0.001  # stopped within a millimetre of that reading
    arm.move_to(above(0.45, -0.2, 0.25), 0.5, 2.0)
    assert emu.admin("world")["carried"] == "box1" and gripper.has_seal()
    arm.move_to(above(0.45, 0.2, 0.25), 0.5, 2.0)
    gripper.vacuum_off()
    time.sleep(0.1)
    world = emu.admin("world")
    assert world["carried"] is None and not gripper.has_seal()
    np.testing.assert_allclose(world["boxes"][0]["center"], [0.45, 0.2], atol=1e-3)


def test_descent_on_the_floor_stops_on_force(ur, robot, cfg):
    arm, gripper = ur
    arm.move_to(above(0.30, -0.2, 0.10), 0.5, 2.0)
    gripper.vacuum_on()
    res = arm.descend_until_contact(0.05, 0.2, 15.0, gripper)
    # The reported force is a wrist F/T reading of a package at or after the controller's stop: the threshold
    # within the reading's noise (3 sigmas of the emulator's FORCE_NOISE_N), not a pre-contact reading of a few N.
    assert res.reason == StopReason.FORCE and res.force >= 15.0 - 3 * FORCE_NOISE_N and not gripper.has_seal()
    z = robot.fk(res.q)[2, 3]
    assert -cfg.gripper.compression - 0.003 < z < -cfg.gripper.compression  # cup squashed, floor pushing
    assert res.vacuum == 0.0


def test_a_force_stop_stands_when_the_receive_stream_runs_behind(ur, emu):
    """The control interface (its own RTDE stream, in a child process) can show the moveL's end before this
    host's receive stream carries the watch's verdict from the same controller cycle: a loaded host read
    that as the travel limit (two CI failures). The verdict is awaited, however late the receive stream."""
    arm, gripper = ur
    arm.move_to(above(0.30, -0.2, 0.10), 0.5, 2.0)
    emu.admin("set", receive_lag_s=0.06)
    res = arm.descend_until_contact(0.05, 0.2, 15.0, gripper)
    assert res.reason == StopReason.FORCE and res.force >= 15.0 - 3 * FORCE_NOISE_N and arm.stopped_by == "controller"
    assert res.travel == pytest.approx(0.10, abs=0.01)  # the floor, 10 cm down, not the 20 cm travel limit


def test_descent_stops_at_its_travel_limit(ur, robot):
    arm, gripper = ur
    arm.move_to(above(0.45, -0.2, 0.20), 0.5, 2.0)
    res = arm.descend_until_contact(0.05, 0.05, 15.0, gripper)
    assert res.reason == StopReason.TRAVEL_LIMIT and res.force < 3.0  # nothing touched: noise only
    assert res.travel == pytest.approx(0.05, abs=0.001)
    assert robot.fk(res.q)[2, 3] == pytest.approx(0.15, abs=0.001)


def test_the_grippers_clock_is_the_controllers_own_time(ur, emu):
    """`cell gripper check` times the vacuum on it: the controller's time (RTDE timestamp), which the emulator
    keeps at its time scale, not the host's monotonic clock."""
    _, gripper = ur
    controller = emu.admin("status")["time"]
    assert gripper.clock() == pytest.approx(controller, abs=0.25)
    assert abs(gripper.clock() - time.monotonic()) > 1.0  # not the host's clock (which counts from its boot)


def test_the_valve_drives_both_seal_sensors(ur, emu, cfg):
    arm, gripper = ur
    switch = URGripper(arm.connection, tool_output=True, vacuum_input=0, tool_input=True)  # digital input only
    assert gripper.analog_input == 0 and switch.analog_input is None
    gripper.vacuum_on()
    assert emu.admin("status")["valve"] is True
    arm.move_to(above(0.45, -0.2, 0.07), 0.5, 2.0)
    res = arm.descend_until_contact(0.05, 0.05, 15.0, switch)
    assert res.reason == StopReason.VACUUM_SEAL
    time.sleep(0.1)  # the sensor settles at full vacuum
    assert switch.has_seal() and gripper.has_seal()
    assert switch.vacuum_level() == 1.0 and gripper.vacuum_level() == pytest.approx(1.0, abs=0.02)
    gripper.vacuum_off()
    assert emu.admin("status")["valve"] is False
    time.sleep(0.2)
    assert not switch.has_seal() and gripper.vacuum_level() < 0.05


def test_injected_protective_stop_fails_moves_until_recover(ur, emu):
    arm, gripper = ur
    t0 = time.monotonic()
    emu.admin("protective_stop")
    time.sleep(0.05)
    assert arm.is_protective_stopped() and arm.safety_mode() == "PROTECTIVE_STOP"
    with pytest.raises(ProtectiveStop, match="stopped"):
        arm.move_to(above(0.45, 0.0, 0.3), 0.5, 1.0)
    with pytest.raises(ProtectiveStop):
        arm.descend_until_contact(0.05, 0.05, 15.0, gripper)
    with pytest.raises(RuntimeError, match="Cannot unlock"):  # the controller's hold-off, seen raw
        arm.connection.dashboard.unlockProtectiveStop()
    arm.recover()
    assert time.monotonic() - t0 >= HOLDOFF
    assert not arm.is_protective_stopped() and emu.admin("status")["program"]
    arm.move_to(above(0.45, 0.0, 0.3), 0.5, 1.0)
    assert arm.tcp_pose()[2, 3] == pytest.approx(0.3, abs=1e-4)


def test_a_collision_over_the_force_limit_is_a_protective_stop(ur, emu):
    arm, gripper = ur
    emu.admin("set", force_limit=30.0)
    arm.move_to(above(0.30, -0.2, 0.03), 0.5, 2.0)
    # seen as the stop, or first as the program ending (the receive interface can lag a package): either way
    # the error gives the force and the travel
    with pytest.raises(ProtectiveStop, match=r"stopped mid-(descent|motion), reading \d+ N after \d+\.\d mm"):
        arm.descend_until_contact(0.05, 0.1, 60.0, gripper)  # the driver would wait for 60 N
    assert "exceeded the limit" in " ".join(emu.admin("status")["messages"])
    arm.recover()
    arm.move_to(above(0.30, -0.2, 0.1), 0.5, 2.0)


def test_a_protective_stop_right_after_a_contact_names_the_contact(ur, emu):
    """RTDE does not say why the arm stopped. One that stops right after a descent's contact most likely stopped
    on the controller's force limit, pressed on by a host that stopped the descent late: the error says so,
    with the contact, and a stop after any other motion does not."""
    arm, gripper = ur
    arm.move_to(above(0.30, -0.2, 0.03), 0.5, 2.0)
    r = arm.descend_until_contact(0.05, 0.1, 15.0)
    assert r.reason == StopReason.FORCE
    emu.admin("protective_stop", reason="test: as if the force limit tripped while braking")
    time.sleep(0.05)
    with pytest.raises(ProtectiveStop, match=r"after the last descent's contact \(stopped on force at \d+ N, "
                                             r"descending at 0.05 m/s\).*force limit"):
        arm.move_to(above(0.30, -0.2, 0.1), 0.5, 2.0)
    arm.recover()
    arm.move_to(above(0.30, -0.2, 0.1), 0.5, 2.0)
    emu.admin("protective_stop", reason="test: a person walked in")
    time.sleep(0.05)
    with pytest.raises(ProtectiveStop) as stop:
        arm.move_to(above(0.30, -0.2, 0.2), 0.5, 2.0)
    assert "contact" not in str(stop.value)
    arm.recover()


def test_a_dropped_connection_reconnects(ur, emu, cfg, robot):
    arm, gripper = ur
    assert emu.admin("drop_connections", outage=1.0)["dropped"] >= 4
    time.sleep(0.1)
    target = above(0.40, -0.1, 0.26)
    arm.move_to(target, 0.5, 2.0)  # reconnects every interface, re-sets the TCP, restarts the script
    np.testing.assert_allclose(arm.tcp_pose()[:3, 3], target[:3, 3], atol=1e-4)
    gripper.vacuum_on()
    assert emu.admin("status")["valve"] is True
    gripper.vacuum_off()
    assert emu.admin("status")["tcp_offset"] == list(cfg.robot.tool_offset)


def test_move_until_contact_through_the_raw_client(ur, robot):
    arm, _ = ur
    arm.move_to(above(0.45, -0.2, 0.10), 0.5, 2.0)
    ctl = arm.connection.control
    assert ctl.moveUntilContact([0.0, 0.0, -0.05, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0, 0.0, 0.0], 0.5)
    # ur_rtde's script moves back to where the contact began: the surface itself
    assert robot.fk(arm.joint_positions())[2, 3] == pytest.approx(TOP, abs=1e-3)


def test_the_force_reading_drifts_noisily_until_zeroed(ur, emu):
    """A wrist F/T reading is not the truth: the emulator adds white noise and a wandering bias, as the real
    sensor has. The driver zeroes it at the start of every descent (zeroFtSensor)."""
    arm, _ = ur
    fz = []
    for _ in range(200):  # 200 samples, one RTDE package (4 ms at 250 Hz) apart
        fz.append(arm.tcp_force()[2])
        time.sleep(0.004)
    fz = np.asarray(fz)
    assert 0.2 < fz.std() < 1.0, fz.std()  # 0.5 N per sample
    # The bias frozen while zeroing: a fast drift running meanwhile walks on between the zeroing and the read, by
    # over 1.5 N when a loaded host's 20 ms sleep takes 100 (a CI failure).
    emu.admin("set", force_noise_n=0.0, force_drift_n=0.0)
    try:
        def zeroed() -> float:
            arm.connection.call("zeroFtSensor", arm.connection.control.zeroFtSensor)
            time.sleep(0.02)  # the receive stream runs a package or two behind the control interface
            return float(np.linalg.norm(arm.tcp_force()[:3]))
        assert zeroed() < 1.5
        emu.admin("set", force_drift_n=3.0)  # a fast drift, to see it in seconds
        time.sleep(2.0)  # 4 s of controller time: ~6 N per axis
        emu.admin("set", force_drift_n=0.0)  # freeze the bias where it drifted to
        time.sleep(0.02)
        drifted = np.linalg.norm(arm.tcp_force()[:3])
        assert drifted > 1.0 and zeroed() < 1e-6, drifted
    finally:
        emu.admin("set", force_noise_n=0.5, force_drift_n=0.05)


def test_the_label_uses_the_actual_joints_lagging_their_target(ur, emu, robot):
    """The joints run a few milliseconds behind their target while moving: at 50 mm/s with a 50 ms lag
    (an emulator setting; 4 ms by default) the target TCP leads the actual one by 2.5 mm. The driver's
    poses and labels come from the actual joints."""
    arm, _ = ur
    c = arm.connection
    arm.move_to(above(0.33, -0.2, 0.2), 0.5, 2.0)
    emu.admin("set", tracking_lag_s=0.05)
    try:
        c.call("speedL", c.control.speedL, [0.0, 0.0, -0.05, 0.0, 0.0, 0.0], 0.5, 0.0)
        time.sleep(0.4)
        target, actual = c.receive.getTargetTCPPose(), c.receive.getActualTCPPose()
        c.call("speedStop", c.control.speedStop, 10.0)
        time.sleep(0.1)
        still = np.subtract(c.receive.getTargetTCPPose()[:3], c.receive.getActualTCPPose()[:3])
        np.testing.assert_allclose(robot.fk(arm.joint_positions())[:3, 3], arm.tcp_pose()[:3, 3], atol=1e-6)
    finally:
        emu.admin("set", tracking_lag_s=0.004)
    lead = actual[2] - target[2]
    assert lead == pytest.approx(0.05 * 0.05, abs=0.0008), lead  # the target is below, ahead of the arm
    assert np.abs(still).max() < 1e-5  # standing still, the arm is where it was told to be


def test_no_controller_is_a_clear_disconnected_error():
    arm = URArm("127.0.0.3", connect_retries=1)  # loopback, but nothing listens there
    t = time.monotonic()
    with pytest.raises(Disconnected, match=r"127\.0\.0\.3.*2 tries"):
        arm.connect()
    assert time.monotonic() - t < 10
