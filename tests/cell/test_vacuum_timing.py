"""Vacuum that takes time, and a release that is checked (instant drivers and the sim cell; the UR driver's
part against the emulator is in tests/drivers/test_ur_vacuum.py).

The seal input lags the contact (ejector, hose and switch: 50-300 ms), so `y` is decided at the contact pose
after `gripper.seal_wait_s`; a seal read with the cup in free air (before the descent, at the rim) pauses the
cell, one on the way down to the rim is not watched; at the place bin the seal must be gone before the arm
leaves."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from cell.config import load_config
from cell.control import request
from cell.daemon import Daemon
from cell.hardware import Hardware, build_hardware
from cell.loop import PickLoop
from cell.policy import Grasp
from conftest import ROOT, daemon_status, instant_dict, wait_for, write_config
from drivers.base import StopReason, VacuumFault
from kinematics import build_robot
from sim_drivers import scripted
from sim_drivers.build import build_instant_cell, build_sim_cell
from sim_drivers.instant import BoxItem
from sim_drivers.sim_robot import Touch
from store import Store


def make_loop(tmp_path, **gripper):
    tmp_path.mkdir(parents=True, exist_ok=True)
    d = instant_dict(tmp_path / "data")
    d["gripper"].update(gripper)
    cfg = load_config(write_config(tmp_path, d))
    robot = build_robot(cfg.robot)
    cam, arm, grip, reset = build_instant_cell(cfg, robot, seed=3, n_items=0)
    store = Store.open(tmp_path / "store", cell_id="t")
    loop = PickLoop(cfg, Hardware(cam, arm, grip, reset), store, sleep=lambda s: None, robot=robot)
    box = BoxItem(0.45, -0.2, 0.08, 0.08, 0.05)  # one box in the middle of the pick bin
    arm.world.items["A"] = [box]
    return loop, box


@pytest.fixture
def loop(tmp_path):
    lp, _ = make_loop(tmp_path)
    yield lp
    lp.close()
    lp.store.close()


def grasp_at(x, y, z=0.05):
    return Grasp((0.0, 0.0), np.array([x, y, z]), True)


def test_y_is_decided_after_the_seal_wait_at_the_contact_pose(tmp_path):
    loop, box = make_loop(tmp_path)
    assert loop.cfg.sim.vacuum_rise_s == pytest.approx(0.15) and loop.cfg.gripper.seal_wait_s > 0.15
    world, grip = loop.hw.arm.world, loop.hw.gripper
    result, success, carried = loop._poke(grasp_at(0.45, -0.2))
    # The cup bottomed out before the vacuum tripped the switch: the descent stopped on force, the seal came
    # during the wait at the contact pose (on the old loop y was 0 here: it read the seal as the descent stopped).
    assert result.reason == StopReason.FORCE and result.vacuum == 0.0
    assert success and carried and grip.clock == pytest.approx(0.15)
    assert world.items["A"] == [] and len(world.items["B"]) == 1
    loop.close()
    loop.store.close()
    # A wait shorter than the rise time: no seal yet when the loop decides, so y = 0 and nothing is carried.
    loop, box = make_loop(tmp_path / "short", seal_wait_s=0.1)
    result, success, carried = loop._poke(grasp_at(0.45, -0.2))
    assert result.reason == StopReason.FORCE and not success and not carried
    assert loop.hw.arm.world.items["A"] == [box]
    loop.close()
    loop.store.close()


def test_a_seal_before_the_descent_pauses_instead_of_labelling(loop):
    grip, arm = loop.hw.gripper, loop.hw.arm
    grip.stuck_high = True  # the vacuum switch stuck high (or an item stuck on the cup)
    with pytest.raises(VacuumFault, match="before the descent.*vacuum switch stuck high"):
        loop._poke(grasp_at(0.45, -0.2))
    # It never went down: still at travel height over the pick point, the valve closed again.
    assert arm.pose[2, 3] == pytest.approx(loop.limits.travel_z) and not grip.on
    assert loop.hw.arm.world.items["A"] and not loop.hw.arm.world.items["B"]


class Spy:
    """The instant gripper, with a seal that reads wherever `reads(z)` says (z: the tooltip height)."""

    def __init__(self, grip, arm, reads):
        self.g, self.arm, self.reads = grip, arm, reads

    def __getattr__(self, name):
        return getattr(self.g, name)

    def has_seal(self) -> bool:
        return self.reads(self.arm.pose[2, 3]) or self.g.has_seal()

    def wait_seal(self, timeout, sealed=True):
        return self.g.wait_seal(timeout, sealed) if not self.reads(self.arm.pose[2, 3]) else sealed


def spy_descents(loop):
    calls = []
    real = loop.hw.arm.descend_until_contact

    def descend(speed, max_travel, force_threshold, gripper=None):
        calls.append((float(loop.hw.arm.pose[2, 3]), float(max_travel), gripper))
        return real(speed, max_travel, force_threshold, gripper)
    loop.hw.arm.descend_until_contact = descend
    return calls


def test_only_a_seal_that_stays_to_the_rim_pauses(loop):
    rim, travel = loop.limits.bins["A"].hi[2], loop.limits.travel_z
    grip = loop.hw.gripper
    # A transient between travel height and the rim (a hose surge as the valve opens): not watched, no stop,
    # no label; the poke goes on to the box and seals there.
    spy = Spy(grip, loop.hw.arm, lambda z: rim + 1e-3 < z < travel - 1e-3)
    loop.hw.gripper = spy
    calls = spy_descents(loop)
    result, success, carried = loop._poke(grasp_at(0.45, -0.2))
    assert [(round(z, 6), round(t, 6), g is None) for z, t, g in calls] == [
        (round(travel, 6), round(travel - rim, 6), True),  # down to the rim: the seal is not watched
        (round(rim, 6), round(rim + loop.cfg.gripper.compression, 6), False)]  # from the rim: it is
    assert result.reason == StopReason.FORCE and success and carried
    assert result.travel == pytest.approx(travel - (0.05 - loop.cfg.gripper.compression))
    # A seal that is still there at the rim, with nothing touched (an item stuck on the cup whose vacuum took a
    # moment to build): a fault, and the descent into the bin never starts.
    loop.hw.arm.world.items["A"] = [BoxItem(0.45, -0.2, 0.08, 0.08, 0.05)]
    spy.reads = lambda z: z < travel - 1e-3
    calls.clear()
    with pytest.raises(VacuumFault, match="at the rim of bin A"):
        loop._poke(grasp_at(0.45, -0.2))
    assert len(calls) == 1 and loop.hw.arm.pose[2, 3] == pytest.approx(rim)


def test_release_blows_off_until_the_seal_is_gone(tmp_path):
    loop, box = make_loop(tmp_path, blowoff_output=1, release_s=0.2)
    grip = loop.hw.gripper
    blown = []
    grip.blow_off = lambda s: blown.append((s, grip.on))
    result, success, carried = loop._poke(grasp_at(0.45, -0.2))
    assert carried and blown == [(0.2, False)]  # after the suction valve closed, for release_s
    assert not grip.has_seal() and loop.hw.arm.world.items["B"]
    # Still sealed after the release (an item stuck to the cup, the switch stuck high): a fault, raised over
    # the place bin before the arm leaves it.
    loop.hw.arm.world.items = {"A": [BoxItem(0.45, -0.2, 0.08, 0.08, 0.05)], "B": []}
    real_off = grip.vacuum_off

    def stuck_off():
        real_off()
        grip.stuck_high = True
    grip.vacuum_off = stuck_off
    with pytest.raises(VacuumFault, match=r"still reads 0\.5 s after releasing over bin B"):
        loop._poke(grasp_at(0.45, -0.2))
    place = loop.bin_centre("B")
    assert np.allclose(loop.hw.arm.pose[:2, 3], place[:2]) and loop.hw.arm.pose[2, 3] == pytest.approx(loop.limits.travel_z)
    loop.close()
    loop.store.close()


def test_the_sim_gripper_vacuum_rises_over_sim_time():
    cfg = load_config(ROOT / "config/sim.yaml", {"sim.n_items": [1, 1]})
    cell = build_sim_cell(cfg)
    grip, world = cell.gripper, cell.world
    # A seal forced on the one item: the switch trips vacuum_rise_s after the touch (leak-free), not at once.
    grip.on, grip.level = True, 0.02
    grip.touch = Touch(0, 1.0, 0.0, cell.arm.tcp_pose())
    grip.rng = np.random.default_rng(0)
    assert grip.try_seal(world.time)
    assert not grip.has_seal() and grip.vacuum_level() < 0.05
    t0 = world.time
    assert grip.wait_seal(1.0)
    rise = world.time - t0
    level = grip.level  # the seal's plateau (0.9 with a little noise)
    expected = 0.15 * np.log(level / (level - 0.6)) / np.log(0.9 / 0.3)
    assert rise == pytest.approx(expected, abs=1e-4) and 0.1 < rise < 0.2
    # A wait shorter than that lets the time pass and says no.
    grip.vacuum_off()
    grip.on, grip.level = True, 0.02
    assert grip.try_seal(world.time)
    t0 = world.time
    assert not grip.wait_seal(0.05) and world.time - t0 == pytest.approx(0.05)


def test_the_sim_descent_stops_on_force_before_the_seal_follows(tmp_path):
    cfg = load_config(ROOT / "config/sim.yaml", {"sim.n_items": [1, 1], "sim.items": [str(heavy_free(tmp_path))]})
    cell = build_sim_cell(cfg)
    xy = cell.world.item_position(0)[:2]
    res = scripted.poke(cell, xy)
    assert res.reason == StopReason.FORCE and not cell.gripper.has_seal()
    assert cell.gripper.wait_seal(cfg.gripper.seal_wait_s)
    cell.gripper.vacuum_off()
    # With a fast vacuum the switch trips before the cup bottoms out, and a watched descent stops on it.
    cell = build_sim_cell(load_config(ROOT / "config/sim.yaml", {"sim.n_items": [1, 1], "sim.vacuum_rise_s": 0.01,
                                                                 "sim.items": [str(heavy_free(tmp_path))]}))
    res = scripted.poke(cell, cell.world.item_position(0)[:2])
    assert res.reason == StopReason.VACUUM_SEAL and cell.gripper.has_seal()


def heavy_free(tmp_path):
    lib = tmp_path / "flat.yaml"
    lib.write_text("items:\n  - {name: slab, shape: box, size: [0.12, 0.10, 0.04], mass: 0.2, "
                   "colours: [[0.3, 0.3, 0.3]], suction: {seal_prob: 1.0}}\n")
    return lib


def test_the_daemon_pauses_on_a_stuck_vacuum_switch(tmp_path):
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    hw = build_hardware(cfg)
    d = Daemon(cfg, hardware=hw, status_stream=open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()

    def status():
        return daemon_status(d.data_dir)
    try:
        wait_for(lambda: status().get("picks", 0) >= 2, what="first picks")
        hw.gripper.stuck_high = True
        s = wait_for(lambda: (s := status()).get("state") == "paused" and s, what="the pause")
        # Before the descent, at the rim or after a release: wherever the poke in flight was when it stuck.
        assert s["reason"].startswith("vacuum: ") and "vacuum switch stuck high" in s["reason"], s["reason"]
        n = s["picks"]
        time.sleep(0.2)
        assert status()["picks"] == n  # paused: nothing labelled from the stuck switch
        hw.gripper.stuck_high = False
        request(d.data_dir, "resume")
        wait_for(lambda: status().get("picks", 0) > n + 1, what="picks after the resume")
    finally:
        if t.is_alive():
            request(d.data_dir, "stop")
            t.join(10)
    with Store.open(d.data_dir, readonly=True) as s:
        assert s.verify() == []

