"""Vacuum timing, a stuck vacuum switch and the blow-off through the real UR driver (ur_rtde) against the
emulator: the vacuum's rise time is an emulator setting (sim.vacuum_rise_s, 150 ms by default), the
switch can be stuck high through the admin port, and the pick loop pauses on it instead of labelling.
Uses the emulator's fixed ports: not to be run in parallel with another emulator test."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")

from cell.hardware import Hardware  # noqa: E402
from cell.loop import PickLoop  # noqa: E402
from cell.policy import Grasp  # noqa: E402
from conftest import connected_ur, emulator_fixtures, sim_ur_dict, write_config  # noqa: E402
from drivers.base import StopReason, VacuumFault  # noqa: E402
from kinematics import pose_from_xyz_rpy  # noqa: E402
from sim_drivers.ur_emulator.admin import AdminError  # noqa: E402
from store import Store  # noqa: E402

BOX = {"name": "box1", "center": [0.45, -0.2], "size": [0.10, 0.10, 0.05]}
TOP = 0.05


@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    d = sim_ur_dict(tmp_path_factory.mktemp("data"))
    return write_config(tmp_path_factory.mktemp("cfg"), d, "ur.yaml")


cfg, emu = emulator_fixtures(time_scale=2.0)


@pytest.fixture(scope="module")
def ur(emu, cfg):
    yield from connected_ur(cfg)


@pytest.fixture(autouse=True)
def fresh(emu, ur, cfg):
    arm, gripper = ur
    if arm.is_protective_stopped():
        arm.recover()
    gripper.vacuum_off()
    emu.admin("set", vacuum_rise_s=cfg.sim.vacuum_rise_s)
    emu.admin("reset", world={"floor_z": 0.0, "boxes": [BOX]})
    time.sleep(0.02)


@pytest.fixture
def loop(ur, cfg, tmp_path):
    arm, gripper = ur
    store = Store.open(tmp_path / "store", cell_id="t")
    lp = PickLoop(cfg, Hardware(None, arm, gripper), store)
    yield lp
    lp.close()
    store.close()


def above(x, y, z):
    return pose_from_xyz_rpy([x, y, z], [np.pi, 0.0, 0.0])


def test_the_seal_lags_the_contact_by_the_rise_time(ur, emu, cfg):
    arm, gripper = ur
    assert emu.admin("status")["vacuum_rise_s"] == pytest.approx(0.15)
    # A slow vacuum, 600 ms: the cup (4 mm of compression at 50 mm/s: 80 ms) has long bottomed out, so the
    # force stops the descent and the switch trips later, while the cup waits at the contact pose. (At the
    # default 150 ms a host that took 70 ms to read the stop saw the seal already.)
    emu.admin("set", vacuum_rise_s=0.6)
    arm.move_to(above(0.45, -0.2, 0.10), 0.5, 2.0)
    gripper.vacuum_on()
    res = arm.descend_until_contact(0.05, 0.1, 15.0, gripper)
    assert res.reason == StopReason.FORCE and not gripper.has_seal()
    assert TOP - 2 * cfg.gripper.compression < arm.tcp_pose()[2, 3] < TOP
    t0 = time.monotonic()
    assert gripper.wait_seal(2.0)
    assert time.monotonic() - t0 < 2.0
    gripper.vacuum_off()
    # A fast vacuum (a setting of the emulator) trips the switch before the cup bottoms out.
    emu.admin("set", vacuum_rise_s=0.01)
    emu.admin("reset", world={"floor_z": 0.0, "boxes": [BOX]})
    arm.move_to(above(0.45, -0.2, 0.10), 0.5, 2.0)
    gripper.vacuum_on()
    res = arm.descend_until_contact(0.05, 0.1, 15.0, gripper)
    assert res.reason == StopReason.VACUUM_SEAL and gripper.has_seal()
    gripper.vacuum_off()


def test_a_seal_stop_is_back_dated_by_the_seal_latency(ur, emu, robot_model, cfg):
    """The switch reads the seal 60 ms after it forms (3 mm of descent at 50 mm/s). The joint angles of
    the cycle that saw it put the label that much deeper; back-dated by the measured latency (RTDE samples
    buffered on the host, controller timestamps), the label is where the cup sealed."""
    arm, gripper = ur
    rise = 0.06
    emu.admin("set", vacuum_rise_s=rise)
    depth = {}
    try:
        for latency in (0.0, rise):
            gripper.seal_latency_s = latency
            emu.admin("reset", world={"floor_z": 0.0, "boxes": [BOX]})
            arm.move_to(above(0.45, -0.2, 0.10), 0.5, 2.0)
            gripper.vacuum_on()
            res = arm.descend_until_contact(0.05, 0.1, 40.0, gripper)  # a force threshold the seal beats
            gripper.vacuum_off()
            assert res.reason == StopReason.VACUUM_SEAL
            # the host reads the controller's stop some 2 ms cycles late on a loaded machine and back-dates from there
            assert res.backdated_s == pytest.approx(latency, abs=0.02)
            depth[latency] = TOP - robot_model.fk(res.q)[2, 3]
    finally:
        gripper.seal_latency_s = 0.0
    # The cup seals once it is pressed half its compression (the emulator's cup, ur_emulator/arm.py): that is
    # where the back-dated label lands; the unbacked one is the switch's 60 ms (3 mm at 50 mm/s) deeper.
    sealed_at = 0.5 * cfg.gripper.compression
    assert abs(depth[rise] - sealed_at) < 0.0007, depth
    assert depth[0.0] - depth[rise] == pytest.approx(0.05 * rise, abs=0.001), depth


@pytest.fixture(scope="module")
def robot_model(cfg):
    from kinematics import build_robot
    return build_robot(cfg.robot)


def test_a_stuck_switch_pauses_the_loop_before_the_descent(loop, ur, emu):
    arm, gripper = ur
    assert emu.admin("vacuum_switch", stuck="high")["switch_stuck"] is True
    time.sleep(0.02)
    assert gripper.has_seal() and not gripper.valve_open()  # high with the valve closed
    with pytest.raises(VacuumFault, match="before the descent"):
        loop._poke(Grasp((0.0, 0.0), np.array([0.45, -0.2, TOP]), True))
    st = emu.admin("status")
    assert st["tcp"][2] == pytest.approx(loop.limits.travel_z, abs=1e-3) and st["valve"] is False
    with pytest.raises(AdminError, match="stuck must be"):
        emu.admin("vacuum_switch", stuck="sideways")
    emu.admin("vacuum_switch", stuck=None)
    time.sleep(0.02)
    assert not gripper.has_seal()


def test_a_ur_poke_waits_for_the_seal_then_checks_its_blown_off_release(loop, ur, emu, cfg):
    arm, gripper = ur
    assert gripper.blowoff_output == cfg.gripper.blowoff_output == 1
    switched = []
    real = gripper._set_output

    def spy(output, on, what):
        switched.append((output, on))
        real(output, on, what)
    gripper._set_output = spy
    try:
        blowing = []
        stop = threading.Event()

        def watch():
            while not stop.is_set():
                blowing.append(emu.admin("status")["blowing"])
                time.sleep(0.01)
        w = threading.Thread(target=watch, daemon=True)
        w.start()
        result, success, carried = loop._poke(Grasp((0.0, 0.0), np.array([0.45, -0.2, TOP]), True))
        stop.set()
        w.join(2)
    finally:
        gripper._set_output = real
    assert result.reason == StopReason.FORCE and success and carried  # y after the seal wait
    world = emu.admin("world")
    assert world["carried"] is None and not gripper.has_seal()
    np.testing.assert_allclose(world["boxes"][0]["center"], loop.bin_centre("B")[:2], atol=2e-3)
    # Valve on, valve off, blow-off on, blow-off off; the emulator saw the blow-off open.
    assert switched == [(0, True), (0, False), (1, True), (1, False)] and any(blowing)
    st = emu.admin("status")
    assert not st["blowing"] and not st["valve"]
    # The blow-off is refused with the suction valve open (it would only blow through the ejector).
    gripper.vacuum_on()
    with pytest.raises(Exception, match="suction valve is still open"):
        gripper.blow_off(0.05)
    gripper.vacuum_off()
    # A switch stuck high at the place bin: the release check faults before the arm leaves.
    gripper.vacuum_on()
    emu.admin("vacuum_switch", stuck="high")
    with pytest.raises(VacuumFault, match="still reads"):
        loop._release("B")
    emu.admin("vacuum_switch", stuck=None)
