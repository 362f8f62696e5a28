"""The structured-light sensor model: its physics, one effect at a time, and its error statistics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cell.config import ConfigError, load_config
from conftest import ROOT
from kinematics.camera import Intrinsics
from sim_drivers.build import bin_world
from sim_drivers.items import ItemType, load_library
from sim_drivers.scene import CEILING_Z
from sim_drivers.sensor import SensorParams, simulate_depth, trace_scene
from sim_drivers.world import BinWorld

QUIET = dict(edge_dropout=0.0, random_dropout=0.0)


@pytest.fixture(scope="module")
def cfg():
    return load_config(ROOT / "config/sim.yaml")


def cam(size=128):
    s = size / 128
    return Intrinsics(size, size, 135 * s, 135 * s, (size - 1) / 2, (size - 1) / 2)


def down_from(xyz):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = xyz
    return T


def one_item_world(cfg, optical, size=(0.10, 0.10, 0.04), xy=(0.45, -0.2), yaw_tilt=None):
    t = ItemType(name="thing", shape="box", size=tuple((v, v) for v in size), mass=(0.2, 0.2),
                 colours=[(0.6, 0.6, 0.6)], optical=optical)
    w = BinWorld(bin_world(cfg).bins, [t], n_items=(1, 1))
    w.reset("A", seed=0)
    T = np.eye(4)
    T[:3, 3] = [xy[0], xy[1], size[2] / 2]
    w.set_item_pose(0, T, settle=False)
    return w


def test_params_validated_with_dotted_names(cfg):
    assert SensorParams.from_dict({}) == SensorParams()
    with pytest.raises(ConfigError, match=r"camera\.sensor\.baselin: unknown parameter"):
        SensorParams.from_dict({"baselin": 0.05})
    with pytest.raises(ConfigError, match=r"camera\.sensor\.edge_dropout: must be between 0 and 1"):
        SensorParams.from_dict({"edge_dropout": 1.5})
    with pytest.raises(ConfigError, match=r"camera\.sensor\.projector_offset: must be a list of 3"):
        SensorParams.from_dict({"projector_offset": [0.05, 0]})
    with pytest.raises(ConfigError, match=r"camera\.sensor\.rgb: must be one of raycast, egl"):
        SensorParams.from_dict({"rgb": "vulkan"})
    from sim_drivers.build import build_sim_cell
    with pytest.raises(ConfigError, match=r"camera\.sensor\.focal_px: must be > 0"):
        build_sim_cell(load_config(ROOT / "config/sim.yaml", {"camera.sensor.focal_px": 0}))  # refused on load


def test_axial_noise_grows_with_depth_squared(cfg):
    w = bin_world(cfg)
    w.reset("A", seed=0, n=0)
    p = dataclasses.replace(SensorParams(), **QUIET)
    std = {}
    for z in (0.5, 1.0):
        T = down_from([0.45, -0.2, z])
        tr = trace_scene(w, cam(), T)
        zt = tr.true_depth()
        e = np.concatenate([(simulate_depth(w, tr, T, p, np.random.default_rng(k)) - zt)[54:74, 54:74].ravel()
                            for k in range(6)])
        std[z] = np.nanstd(e)
    expected = SensorParams().disparity_noise_px / (SensorParams().focal_px * SensorParams().baseline)
    assert std[1.0] == pytest.approx(expected, rel=0.35)  # sigma_z = z^2 sigma_d / (f b) at z = 1 m
    assert 3.0 < std[1.0] / std[0.5] < 5.5  # ~4 = (1.0 / 0.5)^2


def test_disparity_is_quantised(cfg):
    w = bin_world(cfg)
    w.reset("A", seed=0, n=5)
    T = cfg.camera.T_base_cam.matrix()
    p = dataclasses.replace(SensorParams(), disparity_noise_px=0.0, subpixel=0.25, **QUIET)
    tr = trace_scene(w, cam(), T)
    d = simulate_depth(w, tr, T, p, np.random.default_rng(0))
    disp = p.focal_px * p.baseline / d[np.isfinite(d)].astype(np.float64)
    np.testing.assert_allclose(disp / 0.25, np.round(disp / 0.25), atol=2e-3)
    assert np.nanmax(np.abs(d - tr.true_depth())) < 0.85**2 / (p.focal_px * p.baseline) * 0.25  # < one step


def test_projector_shadow_falls_away_from_the_projector(cfg):
    w = one_item_world(cfg, "diffuse", size=(0.06, 0.06, 0.10))
    T = cfg.camera.T_base_cam.matrix()
    p = dataclasses.replace(SensorParams(), projector_offset=(0.15, 0.0, 0.0), **QUIET)
    c = cam(256)
    tr = trace_scene(w, c, T)
    d = simulate_depth(w, tr, T, p, np.random.default_rng(0)).ravel()
    pts = tr.points
    floor = (tr.item < 0) & (np.abs(pts[:, 1] + 0.2) < 0.02) & (pts[:, 2] < 0.01)
    near = lambda lo, hi: floor & (pts[:, 0] > lo) & (pts[:, 0] < hi)  # noqa: E731
    # The projector sits at +x: the item's shadow lies on its -x side, none on its +x side.
    assert np.isnan(d[near(0.39, 0.42)]).mean() > 0.5
    assert np.isnan(d[near(0.48, 0.51)]).mean() == 0.0


def test_transparent_items_are_seen_through(cfg):
    w = one_item_world(cfg, "transparent", size=(0.12, 0.12, 0.05))
    T = cfg.camera.T_base_cam.matrix()
    p = dataclasses.replace(SensorParams(), transparent_hole=0.0, transparent_surface=0.0, **QUIET)
    tr = trace_scene(w, cam(), T)
    d = simulate_depth(w, tr, T, p, np.random.default_rng(0)).ravel()
    on = (tr.item == 0) & np.isfinite(d)
    err = d[on] - tr.true_depth().ravel()[on]
    assert on.sum() > 50 and np.median(err) == pytest.approx(0.05, abs=0.01)  # the floor under it


def test_mirrors_report_the_reflected_path(cfg):
    w = one_item_world(cfg, "mirror", size=(0.12, 0.12, 0.01))
    T = cfg.camera.T_base_cam.matrix()
    p = dataclasses.replace(SensorParams(), mirror_hole=0.0, glare_hole=0.0, **QUIET)
    tr = trace_scene(w, cam(), T)
    d = simulate_depth(w, tr, T, p, np.random.default_rng(0)).ravel()
    on = tr.item == 0
    zt = tr.true_depth().ravel()[on]
    # Facing up, it shows the ceiling: camera -> mirror -> ceiling, metres too far.
    expected = zt + (CEILING_Z - 0.01) * 1.0
    assert np.nanmedian(np.abs(d[on] - expected)) < 0.02 and np.nanmedian(d[on] - zt) > 2.0


def test_glare_holes_on_shiny_items(cfg):
    T = cfg.camera.T_base_cam.matrix()
    holes = {}
    for optical in ("diffuse", "shiny"):
        # Under the camera-projector midpoint, facing up: the specular direction.
        w = one_item_world(cfg, optical, size=(0.12, 0.12, 0.02), xy=(0.4775, 0.0))
        tr = trace_scene(w, cam(), T)
        p = dataclasses.replace(SensorParams(), glare_hole=1.0, shiny_reflect=0.0, **QUIET)
        d = simulate_depth(w, tr, T, p, np.random.default_rng(0)).ravel()
        holes[optical] = int(np.isnan(d[tr.item == 0]).sum())
    assert holes["diffuse"] == 0 and holes["shiny"] > 10


# Documented in sim_drivers/sensor.py: the default sensor's error by optical class at ~0.85 m.
RANGES = {"diffuse": (0.0, 0.005, 0.0, 0.15), "shiny": (0.005, 0.08, 0.02, 0.35),
          "transparent": (0.03, 0.25, 0.2, 0.65), "mirror": (0.3, 5.0, 0.15, 0.65)}


def test_error_statistics_per_optical_class(cfg):
    lib = load_library([ROOT / "config/items/consumer.yaml", ROOT / "config/items/adversarial.yaml"])
    w = BinWorld(bin_world(cfg).bins, lib, n_items=(14, 14), seed=1)
    T = cfg.camera.T_base_cam.matrix()
    p = SensorParams()
    err = {c: [] for c in RANGES}
    holes = {c: [0, 0] for c in RANGES}
    for scene in range(4):
        w.reset("A")
        tr = trace_scene(w, cam(), T)
        d = simulate_depth(w, tr, T, p, np.random.default_rng(scene)).ravel()
        zt = tr.true_depth().ravel()
        for k, c in enumerate(RANGES):
            on = (tr.item >= 0) & (tr.optical == k)
            ok = on & np.isfinite(d)
            err[c].extend(d[ok] - zt[ok])
            holes[c][0] += int((on & ~ok).sum())
            holes[c][1] += int(on.sum())
    for c, (rmse_lo, rmse_hi, hole_lo, hole_hi) in RANGES.items():
        rmse = float(np.sqrt(np.mean(np.square(err[c]))))
        hole = holes[c][0] / holes[c][1]
        assert holes[c][1] > 100, c
        assert rmse_lo <= rmse <= rmse_hi, (c, rmse)
        assert hole_lo <= hole <= hole_hi, (c, hole)
