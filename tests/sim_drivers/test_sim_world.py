"""The MuJoCo bin world: seeded scenes, settling piles, geometry queries, carrying and releasing."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from cell.config import load_config
from conftest import ROOT
from kinematics.camera import Intrinsics, contact_to_pixel
from sim_drivers.build import bin_world
from sim_drivers.items import ItemType
from sim_drivers.sim_robot import disc_samples
from sim_drivers.world import BinWorld


@pytest.fixture(scope="module")
def cfg():
    return load_config(ROOT / "config/sim.yaml")


def box_type(name="block", size=(0.08, 0.06, 0.04), optical="diffuse", **kw) -> ItemType:
    return ItemType(name=name, shape="box", size=tuple((s, s) for s in size), mass=(0.2, 0.2),
                    colours=[(0.7, 0.3, 0.2)], optical=optical, **kw)


def test_same_seed_same_scene(cfg):
    a, b, c = bin_world(cfg), bin_world(cfg), bin_world(cfg)
    a.reset("A", seed=3)
    b.reset("A", seed=3)
    c.reset("A", seed=4)
    assert [i.name for i in a.items] == [i.name for i in b.items]
    pa, pb = a.item_poses(), b.item_poses()
    assert all(np.array_equal(pa[k], pb[k]) for k in pa)
    assert [i.name for i in a.items] != [i.name for i in c.items] or any(
        not np.allclose(pa[k], c.item_poses()[k]) for k in pa)


def test_reset_fills_the_pick_bin_only(cfg):
    w = bin_world(cfg)
    lo, hi = cfg.sim.n_items
    for pick in ("A", "B"):
        w.reset(pick, seed=11)
        other = "B" if pick == "A" else "A"
        assert lo <= len(w.items) <= hi
        assert len(w.items_in_bin(pick)) == len(w.items) and not w.items_in_bin(other)
        assert not w.items_outside()
        v = w.d.qvel.reshape(-1, 6)
        assert np.abs(v).max() < 0.05  # at rest


def test_the_bin_world_is_where_the_config_puts_it(cfg):
    w = bin_world(cfg)
    w.reset("A", seed=0, n=3)
    centre, size = w.bin_box("B")
    np.testing.assert_allclose(size, cfg.bins.place.size)
    np.testing.assert_allclose(centre, np.array(cfg.bins.place.pose.xyz) + [0, 0, size[2] / 2])
    np.testing.assert_allclose(w.bin_pose("A"), cfg.bins.pick.pose.matrix())
    i = cfg.camera.intrinsics
    cam = Intrinsics(cfg.camera.width, cfg.camera.height, i.fx, i.fy, i.ppx, i.ppy)
    T = cfg.camera.T_base_cam.matrix()
    depth, seg = w.true_depth_image(cam, T)
    assert depth.dtype == np.float32 and seg.dtype == np.int16 and depth.shape == (128, 128)
    uv, z = contact_to_pixel(np.array(cfg.bins.place.pose.xyz), T, cam)  # the empty place bin's floor
    u, v = np.round(uv).astype(int)
    assert seg[v, u] == -1
    assert depth[v, u] == pytest.approx(z, abs=2e-3)
    seen = set(np.unique(seg).tolist()) - {-1}
    assert seen and seen <= {it.index for it in w.items_in_bin("A")}
    z_floor, geom, _ = w.cast_down(np.array([cfg.bins.place.pose.xyz[:2]]), 1.0)
    assert z_floor[0] == pytest.approx(cfg.bins.place.pose.xyz[2], abs=1e-9) and w.geom_item[geom[0]] == -1


def test_a_carried_item_lands_where_it_is_released(cfg, caplog):
    w = BinWorld(bin_world(cfg).bins, [box_type()], n_items=(2, 2))
    w.reset("A", seed=0)
    T_tool = w.item_pose(0) @ np.diag([1.0, -1.0, -1.0, 1.0])
    T_tool[2, 3] += 0.02
    grip = np.linalg.inv(T_tool) @ w.item_pose(0)
    w.attach(0, T_tool)
    assert w.bin_of(0) is None and len(w.items_in_bin("A")) == 1
    over_b = T_tool.copy()
    over_b[:3, 3] = [*w.bin_box("B")[0][:2], 0.3]
    w.carry(over_b)
    np.testing.assert_allclose(np.linalg.inv(over_b) @ w.item_pose(0), grip, atol=1e-9)  # rigidly held
    assert w.release().index == 0
    assert w.bin_of(0) == "B" and not w.escaped
    # Dropped over the table: it rests outside both bins, and that is logged and counted.
    w.attach(1, w.item_pose(1))
    off = np.eye(4)
    off[:3, 3] = [0.45, 0.6, 0.2]
    w.carry(off)
    with caplog.at_level(logging.WARNING, logger="sim_drivers.world"):
        w.release()
    assert w.escaped == [w.items[1].name] and [it.index for it in w.items_outside()] == [1]
    assert "outside both bins" in caplog.text


def test_a_pressing_cup_nudges_the_pile(cfg):
    ball = ItemType(name="ball", shape="sphere", radius=(0.04, 0.04), mass=(0.1, 0.1), colours=[(1, 0, 0)])
    w = BinWorld(bin_world(cfg).bins, [ball], n_items=(1, 1))
    w.reset("A", seed=0)
    T = np.eye(4)
    T[:3, 3] = w.bin_pose("A")[:3, 3] + [0, 0, 0.04]
    w.set_item_pose(0, T)
    before = w.item_position(0)
    xy = before[:2] + [0.03, 0.0]
    z, _, _ = w.cast_down(xy + disc_samples(w.cup_radius), 1.0)
    f = w.press(np.array([xy[0], xy[1], np.nanmax(z) - 0.004]), 15.0)  # off-centre, compressed
    assert f > 0
    assert w.pile_disturbed
    w.settle()
    moved = w.item_position(0) - before
    assert moved[0] < -1e-4 and np.linalg.norm(moved) < 0.05  # pushed away from the cup, gently
    assert w.bin_of(0) == "A"
    _, g, _ = w.cast_down(xy[None], 1.0)
    assert w.geom_item[g[0]] in (-1, 0)  # the parked cup is invisible to rays
