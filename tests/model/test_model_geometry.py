"""model/geometry.py: per-pixel maps of the cell's geometry against hand-computed pixels, the plausibility
mask, the store meta the daemon writes and `cell data geometry` adds to an older store."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from conftest import instant_dict, write_config
from model.geometry import META_KEY, BinBox, CellGeometry, GeometryError, geometry_maps, native_grid, plausible, read_geometry

# config/sim.yaml: straight down from 0.9 m over (0.45, 0): rpy (pi, 0, 0), so cam x = base x, cam y = -base y.
T_DOWN = np.array([[1.0, 0, 0, 0.45], [0, -1, 0, 0.0], [0, 0, -1, 0.9], [0, 0, 0, 1]])
INTR = {"fx": 135.0, "fy": 135.0, "ppx": 63.5, "ppy": 63.5}
BIN_A = BinBox(0.45, -0.2, 0.15, 0.17, 0.0, 0.0, 0.12)  # bins.pick: floor centre (0.45, -0.2, 0), 0.30 x 0.34 x 0.12
BIN_B = BinBox(0.45, 0.2, 0.15, 0.17, 0.0, 0.0, 0.12)
GEOM = CellGeometry({"A": BIN_A, "B": BIN_B}, T_DOWN, None)


def maps_at(u: float, v: float, geom: CellGeometry = GEOM) -> dict[str, float]:
    m = geometry_maps(geom, INTR, torch.tensor([[u]]), torch.tensor([[v]]))
    return {k: float(t[0, 0]) for k, t in m.items()}


def test_a_pixel_over_the_bins_floor_sees_the_floor_at_the_cameras_height():
    # base y = -0.2 under the camera's ray: cam y = +0.2 at depth 0.9, v = ppy + fy * 0.2 / 0.9 = 93.5
    m = maps_at(63.5, 93.5)
    assert m["surface"] == pytest.approx(0.9 - 0.0, abs=1e-6)  # camera height - floor z
    assert m["inside"] == 1.0 and m["far"] == pytest.approx(0.9, abs=1e-6)
    assert m["near"] == pytest.approx(0.9 - 0.35, abs=1e-6)  # floor depth - the default max item height
    assert m["wall"] == pytest.approx(0.15, abs=1e-6)  # the floor point is 0.15 m from the x walls, 0.17 from the y walls
    assert (m["ray_x"], m["ray_y"]) == pytest.approx((0.0, 0.2 / 0.9), abs=1e-6)
    higher = CellGeometry(GEOM.bins, T_DOWN, 0.2)
    assert maps_at(63.5, 93.5, higher)["near"] == pytest.approx(0.7, abs=1e-6)


def test_a_steep_ray_meets_the_inner_wall_before_the_floor():
    # ray_y = 0.44: crosses the rim (z 0.12, depth 0.78) at base y -0.343, inside; would meet the floor at y -0.396,
    # past the far wall at y -0.37, which it meets at depth 0.37 / 0.44
    m = maps_at(63.5, 63.5 + 135 * 0.44)
    assert m["surface"] == pytest.approx(0.37 / 0.44, abs=1e-6) and m["far"] == pytest.approx(0.37 / 0.44, abs=1e-6)
    assert m["inside"] == 0.0 and m["wall"] == 0.0


def test_a_pixel_between_the_bins_has_no_bound():
    m = maps_at(63.5, 63.5)  # straight down onto (0.45, 0): between the bins' footprints (|y| < 0.03)
    assert m["inside"] == 0.0 and m["near"] == 0.0 and math.isinf(m["far"])
    assert m["surface"] == pytest.approx(0.9, abs=1e-6)  # the filler: the lowest floor's plane
    assert m["wall"] == pytest.approx(-0.03, abs=1e-6)  # the rim point is 3 cm from either bin


def test_geometry_holds_for_a_turned_bin_under_a_tilted_camera():
    """A yawed bin's footprint and an oblique camera: the floor depth is where the ray meets z = floor."""
    a = math.radians(20)
    Rx = np.array([[1, 0, 0], [0, -math.cos(a), -math.sin(a)], [0, math.sin(a), -math.cos(a)]])  # tilted 20 degrees about x
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rx, (0.45, 0.1, 1.0)
    geom = CellGeometry({"A": BinBox(0.45, -0.2, 0.2, 0.1, math.radians(90), 0.05, 0.2)}, T, 0.1)
    m = maps_at(63.5, 63.5, geom)  # the optical axis: base direction (0, -sin a, -cos a)
    t = (1.0 - 0.05) / math.cos(a)
    assert 0.1 - t * math.sin(a) == pytest.approx(-0.2458, abs=1e-3)  # inside the turned box (|dy| <= 0.2)
    assert m["surface"] == pytest.approx(t, abs=1e-6) and m["inside"] == 1.0
    assert m["near"] == pytest.approx((1.0 - 0.15) / math.cos(a), abs=1e-6)
    # turned by 90 degrees the box is 0.2 wide along base x: 0.1 m from its walls at x = 0.45
    assert m["wall"] == pytest.approx(0.1, abs=1e-6)


def test_the_geometry_grid_follows_every_resize_or_crop():
    u, v = native_grid(64, 64, (128, 128))
    assert float(u[0, 0, 0]) == pytest.approx(0.5) and float(v[0, 63, 0]) == pytest.approx(126.5)
    u, v = native_grid(4, 4, origin=[[10, 20], [0, 5]])
    assert u.shape == (2, 4, 4) and float(u[0, 0, 3]) == 13 and float(v[1, 2, 0]) == 7


def test_readings_the_geometry_rules_out_become_holes():
    u, v = torch.tensor([[63.5, 63.5]]), torch.tensor([[93.5, 63.5]])  # over bin A's floor; between the bins
    m = geometry_maps(GEOM, INTR, u, v)
    for reading, kept_in_bin in ((0.9, True), (0.91, True), (0.92, False), (3.0, False), (0.55, True), (0.53, False)):
        d = torch.tensor([[reading, reading]])
        out = plausible(d, m["near"], m["far"], margin=0.015)
        assert bool(torch.isfinite(out[0, 0])) == kept_in_bin, reading
        assert float(out[0, 1]) == pytest.approx(reading)  # no bound outside the bins
    holes = plausible(torch.tensor([[0.0, math.nan]]), m["near"], m["far"])
    assert torch.isnan(holes).all()


def test_geometry_meta_reads_back_or_names_the_fault():
    back = CellGeometry.from_meta(GEOM.to_meta())
    assert back.bins == GEOM.bins and np.allclose(back.T_base_cam, T_DOWN) and back.max_item_height is None
    with pytest.raises(GeometryError, match="bins.A"):
        CellGeometry.from_meta({"bins": {"A": {"center_xy": [0, 0], "half_xy": [0.1, -1], "floor_z": 0, "rim_z": 0.1}}})
    with pytest.raises(GeometryError, match="bins"):
        CellGeometry.from_meta({"bins": {}})
    with pytest.raises(GeometryError, match="T_base_cam"):
        CellGeometry.from_meta({**GEOM.to_meta(), "T_base_cam": [[1, 2]]})


def test_the_daemon_writes_its_geometry_into_the_store(tmp_path):
    from cell.config import load_config
    from cell.daemon import Daemon
    from store import StoreReader

    d = instant_dict(tmp_path / "data")
    d["bins"]["max_item_height"] = 0.25
    cfg = load_config(write_config(tmp_path, d))
    daemon = Daemon(cfg, status_stream=open(os.devnull, "w"))
    daemon.hw.close()
    daemon.store.close()
    with StoreReader.open(tmp_path / "data") as r:
        geom = read_geometry(r)
    assert geom.bins == GEOM.bins and geom.max_item_height == 0.25
    assert np.allclose(geom.T_base_cam, T_DOWN, atol=1e-9)


def _store_with_a_record(path, T=T_DOWN):
    from conftest import make_poke
    from store import Store

    with Store.open(path, cell_id="c1") as s:
        s.append(make_poke(T_base_cam=T))


def test_cell_data_geometry_adds_the_meta_to_an_older_store(tmp_path, capsys):
    from cell.cli import main
    from store import StoreReader

    _store_with_a_record(tmp_path / "s")
    with StoreReader.open(tmp_path / "s") as r:
        assert read_geometry(r) is None  # collected before the daemon wrote it
    assert main(["data", "geometry", str(tmp_path / "s"), "--config", "config/sim.yaml", "--max-item-height", "0.2"]) == 0
    with StoreReader.open(tmp_path / "s") as r:
        geom = read_geometry(r)
        assert len(r) == 1
    assert geom.bins == GEOM.bins and geom.max_item_height == 0.2
    assert META_KEY in capsys.readouterr().out


def test_cell_data_geometry_refuses_another_cells_config(tmp_path, capsys):
    from cell.cli import main
    from store import StoreReader

    _store_with_a_record(tmp_path / "s", T=np.eye(4))
    assert main(["data", "geometry", str(tmp_path / "s"), "--config", "config/sim.yaml"]) == 2
    assert "T_base_cam" in capsys.readouterr().err
    with StoreReader.open(tmp_path / "s") as r:
        assert read_geometry(r) is None
