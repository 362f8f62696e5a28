"""Bins turned about z (`bins.*.pose.rpy` yaw): safety, the policy, the empty-bin check and the sim worlds all
use the rotated box, not the axis-aligned footprint of the unrotated one nor the rotated box's bounding box."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from cell.config import load_config
from cell.hardware import Hardware, build_hardware
from cell.loop import PickLoop
from cell.policy import EmptyBinDetector, RandomPolicy
from cell.preflight import check_config
from cell.safety import SafetyLimits, bin_box
from conftest import instant_dict, sim_dict, write_config
from drivers.base import SafetyViolation
from kinematics import build_robot
from sim_drivers.build import build_instant_cell
from sim_drivers.instant import BoxItem
from store import Store

YAW = np.radians(30.0)
SIZE = [0.26, 0.30, 0.12]  # a little smaller than sim.yaml's, so the turned pick bin clears the place bin


def turned(d: dict, yaw: float = YAW) -> dict:
    d = copy.deepcopy(d)
    d["bins"]["pick"]["pose"]["rpy"] = [0.0, 0.0, float(yaw)]
    d["bins"]["pick"]["size"] = list(SIZE)
    return d


def local(cfg, p):
    """A base-frame point in the pick bin's own frame (origin at the centre of its floor), from its pose."""
    T = cfg.bins.pick.pose.matrix()
    return (np.asarray(p, float) - T[:3, 3]) @ T[:3, :3]


def to_base(cfg, q):
    T = cfg.bins.pick.pose.matrix()
    return T[:3, :3] @ np.asarray(q, float) + T[:3, 3]


def in_unturned_footprint(cfg, p, margin=0.0):
    c, (sx, sy, _) = np.asarray(cfg.bins.pick.pose.xyz), cfg.bins.pick.size
    return abs(p[0] - c[0]) <= sx / 2 - margin and abs(p[1] - c[1]) <= sy / 2 - margin


@pytest.fixture
def cfg(tmp_path):
    return load_config(write_config(tmp_path, turned(instant_dict(tmp_path / "data"))))


def test_safety_allows_exactly_the_turned_bin(cfg):
    assert check_config(cfg) == []  # a yaw is fine now
    limits = SafetyLimits(cfg)
    hx, hy = SIZE[0] / 2, SIZE[1] / 2
    r = cfg.gripper.cup_diameter / 2
    # Near a corner of the turned bin: inside it (cup radius to spare), outside the unturned footprint.
    inside = to_base(cfg, [hx - r - 0.01, hy - r - 0.01, 0.05])
    assert not in_unturned_footprint(cfg, inside)
    limits.check_point(inside, "test")
    limits.check_segment(to_base(cfg, [0, 0, 0.05]), inside, "test")
    # Just past the turned bin's long wall: inside its axis-aligned bounding box, outside the bin.
    outside = to_base(cfg, [hx + 0.01, 0.0, 0.05])
    corners = np.array([to_base(cfg, [sx * hx, sy * hy, 0]) for sx in (-1, 1) for sy in (-1, 1)])
    assert np.all(outside[:2] > corners[:, :2].min(0)) and np.all(outside[:2] < corners[:, :2].max(0))
    with pytest.raises(SafetyViolation, match="below the bins' rim"):
        limits.check_point(outside, "test")
    # Above the rim the wall is no obstacle.
    limits.check_point(outside + [0, 0, SIZE[2]], "test")
    box = bin_box(cfg.bins.pick)
    assert box.contains(inside) and not box.contains(outside)


def test_config_refuses_tilted_or_overlapping_turned_bins(tmp_path):
    d = turned(instant_dict(tmp_path / "data"))
    d["bins"]["pick"]["pose"]["rpy"] = [0.05, 0.0, float(YAW)]
    problems = check_config(load_config(write_config(tmp_path, d)))
    assert any(p.startswith("bins.pick.pose.rpy") and "roll and pitch 0" in p for p in problems), problems
    # A longer pick bin clears the place bin as it is; turned by 45 deg its corner reaches into it (while the
    # turned footprint's bounding box would have overlapped at any yaw between).
    d = instant_dict(tmp_path / "data")
    d["bins"]["pick"]["size"] = [0.30, 0.38, 0.12]
    assert check_config(load_config(write_config(tmp_path, d, "b.yaml"))) == []
    d["bins"]["pick"]["pose"]["rpy"] = [0.0, 0.0, float(np.radians(45))]
    problems = check_config(load_config(write_config(tmp_path, d, "c.yaml")))
    assert "bins: the pick and place bins overlap" in problems
    d["bins"]["pick"]["pose"]["rpy"] = [0.0, 0.0, float(np.radians(90))]  # turned a quarter: 0.38 along x
    problems = check_config(load_config(write_config(tmp_path, d, "e.yaml")))
    assert "bins: the pick and place bins overlap" not in problems


def test_policy_samples_only_pixels_inside_the_turned_bin(cfg):
    robot = build_robot(cfg.robot)
    cam, _, _, _ = build_instant_cell(cfg, robot, seed=1)
    frame = cam.read()
    box = SafetyLimits(cfg).bins["A"]
    T = cfg.camera.T_base_cam.matrix()
    m = cfg.policy.wall_margin
    targets = np.array([RandomPolicy(m, seed=s).choose(frame, box, T).target for s in range(200)])
    q = np.array([local(cfg, p) for p in targets])
    assert np.all(np.abs(q[:, 0]) <= SIZE[0] / 2 - m + 1e-9) and np.all(np.abs(q[:, 1]) <= SIZE[1] / 2 - m + 1e-9)
    # ...and it uses all of the turned bin, not only where it overlaps the unturned footprint.
    assert sum(not in_unturned_footprint(cfg, p, m) for p in targets) >= 5


def test_empty_bin_check_looks_inside_the_turned_bin(cfg):
    robot = build_robot(cfg.robot)
    cam, arm, _, _ = build_instant_cell(cfg, robot, seed=1)
    world, box, T = arm.world, SafetyLimits(cfg).bins["A"], cfg.camera.T_base_cam.matrix()
    det = EmptyBinDetector(cfg.empty_bin.depth_tolerance, cfg.policy.wall_margin)
    assert not det.is_empty(cam.read(), box, T)  # the seeded pile
    # One box in a corner of the turned bin, outside the unturned footprint: the bin is not empty.
    c = to_base(cfg, [SIZE[0] / 2 - 0.05, -(SIZE[1] / 2 - 0.05), 0.0])
    assert not in_unturned_footprint(cfg, c, 0.03)
    world.items["A"] = [BoxItem(c[0], c[1], 0.05, 0.05, 0.05)]
    assert not det.is_empty(cam.read(), box, T)
    mask = det._mask(cam.read(), box, T)
    assert mask.sum() > 100
    world.items["A"] = []
    assert det.is_empty(cam.read(), box, T)


def test_the_instant_world_fills_the_turned_bin_it_finds(cfg):
    robot = build_robot(cfg.robot)
    _, arm, _, _ = build_instant_cell(cfg, robot, seed=4, n_items=30)
    w = arm.world
    for it in w.items["A"]:  # every box's footprint lies inside the turned bin
        for dx in (-it.sx / 2, it.sx / 2):
            for dy in (-it.sy / 2, it.sy / 2):
                q = local(cfg, [it.x + dx, it.y + dy, 0.0])
                assert abs(q[0]) <= SIZE[0] / 2 + 1e-9 and abs(q[1]) <= SIZE[1] / 2 + 1e-9
    corner = to_base(cfg, [SIZE[0] / 2 - 0.01, SIZE[1] / 2 - 0.01, 0])
    past_wall = to_base(cfg, [SIZE[0] / 2 + 0.01, 0, 0])
    assert w.bin_at(corner[0], corner[1]) == "A" and w.bin_at(past_wall[0], past_wall[1]) is None


def test_a_loop_pokes_the_items_of_a_turned_sim_bin(tmp_path):
    d = turned(sim_dict())
    d["cell"]["data_dir"] = str(tmp_path / "data")
    d["retrain"]["enabled"] = False
    d["sim"].update(n_items=[6, 6], auto_reset_after_swaps=0)
    cfg = load_config(write_config(tmp_path, d))
    assert check_config(cfg) == []
    hw = build_hardware(cfg)
    world = hw.sim.world if hw.sim is not None else None
    assert world is not None
    assert len(world.items_in_bin("A")) == 6  # the pile landed inside the turned walls
    # The walls are where the turned bin's are: straight down just inside a corner is the bin's floor (or an
    # item), just outside its long wall the wall top or the table, never the floor inside.
    floor = cfg.bins.pick.pose.xyz[2]
    corner = to_base(cfg, [SIZE[0] / 2 - 0.005, SIZE[1] / 2 - 0.005, 0])
    wall = to_base(cfg, [SIZE[0] / 2 + 0.008, 0.0, 0])  # in the wall (15 mm thick)
    z, _, _ = world.cast_down(np.array([corner[:2], wall[:2]]), 1.0)
    assert z[0] >= floor - 1e-6 and z[1] == pytest.approx(floor + SIZE[2], abs=1e-6)
    store = Store.open(tmp_path / "store", cell_id="t")
    loop = PickLoop(cfg, Hardware(hw.camera, hw.arm, hw.gripper, hw.reset_bins, sim=hw.sim), store,
                    sleep=lambda s: None)
    try:
        loop.park()
        for _ in range(8):
            loop.attempt()
        loop.writer.flush()
        recs = list(store.records())
    finally:
        loop.close()
        store.close()
    assert len(recs) >= 6 and all(r.bin == "A" for r in recs)
    r_cup = cfg.gripper.cup_diameter / 2
    for r in recs:  # every contact inside the turned walls, the cup clear of them
        q = local(cfg, r.contact)
        assert abs(q[0]) <= SIZE[0] / 2 - r_cup + 1e-6 and abs(q[1]) <= SIZE[1] / 2 - r_cup + 1e-6
    assert sum(r.extra.get("item") is not None for r in recs) >= 3  # it pokes items, not only the floor
