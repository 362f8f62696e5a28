"""The stops consistent with a contact seen at a pixel (model/prior.py `world_crossings`, `cup_cross_residual`).

The label's pixel g is the tooltip's stop projected into the image. Where the rim caught a taller neighbour, the cup
stopped above a lower surface, so g's own visible point lies elsewhere (farther along g's ray) and the visible point's
reading (`world_footprint`) can miss the neighbour. Every stop that projects onto g is a candidate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.geometry import geometry_maps, native_grid
from model.network import build_network
from model.prior import bins_extent, world_crossings
from test_model_world_prior import FX, GEOM, INTR, R_CUP, T_DOWN, N, pixel_of, prior_of, render_box

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def crossings_of(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u, v = native_grid(N, N)
    m = geometry_maps(GEOM, INTR, u, v, T_base_cam=T_DOWN)
    ref = torch.tensor([float(np.nanmedian(depth))])
    d = torch.from_numpy(depth)[None, None]
    near, mean = world_crossings(d, m["ray_x"][None], m["ray_y"][None], T_DOWN, R_CUP,
                                 bins_extent(GEOM.bins.values(), 0.05), ref)
    return near[0, 0].numpy(), mean[0, 0].numpy()


def test_a_rim_caught_beyond_a_boxs_far_edge_is_a_stop_that_g_can_show_though_g_sees_the_floor():
    top = 0.1  # a 5 cm box from x = 0.45 (under the camera) to 0.50
    depth = render_box(0.40, 0.50, -0.05, 0.05, top)
    # The cup over a floor point 15 mm past the far edge stops on the box's top: the contact (x 0.515, z 0.1)
    # projects to g, whose ray goes on down to the floor 23 mm past the edge, out of the rim's reach.
    c, r = pixel_of(0.515, 0.0, top)
    assert depth[r, c] == pytest.approx(0.9, abs=1e-4)  # g sees the floor
    assert prior_of(depth)[r, c] == pytest.approx(0.9, abs=0.002)  # and the visible point's reading is the floor's stop
    near, mean = crossings_of(depth)
    assert near[r, c] == pytest.approx(0.9 - top, abs=0.003)  # the nearest consistent stop: the box's top
    assert 0.9 - top + 0.01 < mean[r, c] < 0.9 - 0.01  # the floor's stop is one too: their mean lies between
    c, r = pixel_of(0.47, 0.0, top)  # on the top, far from the edges: one stop only
    assert near[r, c] == pytest.approx(0.9 - top, abs=0.002) and mean[r, c] == pytest.approx(0.9 - top, abs=0.002)
    c, r = pixel_of(0.30, 0.0, 0.0)  # bare floor far from the box
    assert mean[r, c] == pytest.approx(0.9, abs=0.002)


def test_a_hole_on_a_boxs_top_reads_the_top_from_the_points_around_it():
    top = 0.1
    depth = render_box(0.40, 0.50, -0.05, 0.05, top)
    c, r = pixel_of(0.45, 0.0, top)
    depth[r - 1:r + 2, c - 1:c + 2] = np.nan  # a dark patch the sensor returns nothing from
    near, mean = crossings_of(depth)
    assert mean[r, c] == pytest.approx(0.9 - top, abs=0.002)
    assert near[r, c] == pytest.approx(0.9 - top, abs=0.002)


def test_the_untrained_cross_network_predicts_the_crossings_mean_with_two_more_channels():
    depth = torch.from_numpy(np.stack([render_box(0.40, 0.50, -0.05, 0.05, 0.1), render_box(0.3, 0.4, 0.0, 0.1, 0.05)]))[:, None]
    cam = {**INTR, "width": N, "height": N}
    kw = dict(prior_fx_px=FX, geometry=GEOM.to_meta(), camera=cam, depth_ref=0.85)
    net = build_network("small", prior="cup_cross_residual", **kw).eval()
    world = build_network("small", prior="cup_world_residual", **kw)
    assert net.depth_encoder.body.conv1.weight.shape[1] == world.depth_encoder.body.conv1.weight.shape[1] + 2
    with torch.no_grad():
        z, _ = net(torch.zeros(2, 3, N, N, dtype=torch.uint8), depth)
    means = np.stack([crossings_of(d[0].numpy())[1] for d in depth])
    visible = np.stack([prior_of(d[0].numpy()) for d in depth])
    want = torch.from_numpy(np.where(np.isfinite(means), means, visible))[:, None]
    torch.testing.assert_close(z, want, rtol=0, atol=1e-5)


def test_the_crossings_reading_alone_is_a_baseline_row(monkeypatch):
    import model.geometry as geometry
    from cell.evaluation.report import METHODS
    from model.baselines import Split, sensor_baselines, world_prior_at_points

    top = 0.1
    depths = [render_box(0.40, 0.50, -0.05, 0.05, top) for _ in range(6)]
    g = np.array([pixel_of(0.47, 0.0, top)] * 3 + [pixel_of(0.515, 0.0, top)] * 3, float)
    recs = [{"root": "r", "id": i, "g_u": g[i, 0], "g_v": g[i, 1], "intrinsics": INTR, "width": N, "height": N}
            for i in range(6)]
    monkeypatch.setattr(geometry, "record_poses", lambda roots: {("r", i): T_DOWN for i in range(6)})
    world, cross = world_prior_at_points(GEOM, recs, depths, readings=("visible", "cross"))
    assert world[:3] == pytest.approx(cross[:3], abs=1e-6)  # on the top: one stop
    assert (cross[3:] < world[3:] - 0.01).all()  # past the far edge the crossings hold the box's top, g's own point not
    z = np.full(6, 0.9 - top)
    s = Split(depths, g, z, fx=np.full(6, FX), episodes=np.arange(6), masked=depths, world=world, cross=cross)
    rows = sensor_baselines(s, s, sigmas=(1.0,))
    assert rows["prior_cup_cross"]["rmse_mm"] < rows["prior_cup_world"]["rmse_mm"]
    assert {"prior_cup_cross", "prior_cup_cross_bc"} <= set(rows) and not set(rows) - set(METHODS)
