"""The physics prior: the sensor depth's minimum over the cup's footprint, as an input channel or a residual base."""

import numpy as np
import pytest
import torch

from conftest import synthetic_store
from model.config import ConfigError, TrainConfig
from model.data import DataError, focal_px
from model.io import load_model
from model.network import build_network
from model.prior import footprint_min, footprint_min_np
from model.synthetic import render_scene
from model.train import train

R_CUP = 0.017
QUICK = dict(image_size=32, epochs=1, batch_size=16, num_workers=0, min_train=8, lr=3e-3)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def brute_footprint_min(d: np.ndarray, fx: float, r_cup: float) -> np.ndarray:
    """The definition, pixel by pixel: the minimum valid depth with (dx^2 + dy^2) <= r^2, r = fx r_cup / z at the
    pixel's own depth (the image's valid median at a hole, and at least half of it)."""
    h, w = d.shape
    ok = np.isfinite(d) & (d > 0)
    med = np.median(d[ok])
    out = np.full((h, w), np.nan)
    for y in range(h):
        for x in range(w):
            z = max(d[y, x] if ok[y, x] else med, 0.5 * med)
            r = fx * r_cup / z
            n = int(np.ceil(r))
            ys, xs = np.mgrid[max(0, y - n):min(h, y + n + 1), max(0, x - n):min(w, x + n + 1)]
            inside = ((ys - y) ** 2 + (xs - x) ** 2 <= r * r) & ok[ys, xs]
            if inside.any():
                out[y, x] = d[ys, xs][inside].min()
    return out


def _scene(seed=0, w=48, h=40):
    return render_scene(np.random.default_rng(seed), w, h)  # boxes (steps of 25-90 mm), holes, shadows


def test_footprint_minimum_equals_the_brute_force_disc():
    depth = _scene()["depth"]
    assert np.isnan(depth).mean() > 0.05  # holes to ignore
    fx = 200.0  # ~4 px cup radius at 0.85 m: rings of several sizes, fractional radii
    want = brute_footprint_min(depth.astype(np.float64), fx, R_CUP)
    got = footprint_min_np(depth, fx, R_CUP)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.nanmax(np.abs(got - want)) < 1e-3  # within 1 mm (in fact float32-exact)
    assert np.nanmax(np.abs(got - want)) < 1e-6
    # and the test can tell a wrong footprint: one pixel wider is off by centimetres at the item edges
    wider = brute_footprint_min(depth.astype(np.float64), fx * (1 + 1 / 4.2), R_CUP)
    assert np.nanmax(np.abs(wider - want)) > 0.02


def test_the_batch_footprint_minimum_is_each_images_own_holes_included():
    a, b = _scene(1)["depth"], _scene(2)["depth"]
    b = b.copy()
    b[:, :20] = np.nan  # a band of holes wider than the disc
    batch = footprint_min(torch.from_numpy(np.stack([a, b]))[:, None], 135.0, R_CUP)[:, 0].numpy()
    for one, d in zip(batch, (a, b)):
        np.testing.assert_array_equal(one, footprint_min_np(d, 135.0, R_CUP))
    r = 135.0 * R_CUP / np.nanmedian(b)
    assert np.isnan(batch[1][:, : int(20 - r - 1)]).all() and np.isfinite(batch[1][:, 20:]).mean() > 0.9


def test_the_residual_network_predicts_the_prior_at_init():
    depth = torch.from_numpy(np.stack([_scene(s, 64, 64)["depth"] for s in (3, 4)]))[:, None]
    rgb = torch.from_numpy(np.stack([_scene(s, 64, 64)["rgb"] for s in (3, 4)])).permute(0, 3, 1, 2)
    depth[1, 0, 10:30, 10:30] = torch.nan  # a hole bigger than the cup: there the base is the reference
    depth[0, 0, 40, 40] = 0.05  # a spurious near reading: the base stays within the depth input's range
    net = build_network("small", depth_ref=0.85, prior="cup_min_residual", prior_fx_px=70.0).eval()
    with torch.no_grad():
        z, v = net(rgb, depth)
    prior = footprint_min(depth, 70.0, R_CUP)
    ref = net.reference(depth).view(2, 1, 1, 1).expand_as(prior)
    want = torch.where(torch.isfinite(prior), prior.clamp(min=ref - 0.5), ref)  # DEPTH_CLIP * depth_scale
    assert torch.isnan(prior).any() and prior[0, 0, 40, 40] == pytest.approx(0.05)
    torch.testing.assert_close(z, want, rtol=0, atol=1e-6)
    assert z[0, 0, 40, 40] == pytest.approx(float(ref[0, 0, 0, 0]) - 0.5, abs=1e-6)
    assert (v > 0).all()
    # the plain network starts at the image's reference instead: the prior is what makes the difference
    plain = build_network("small", depth_ref=0.85).eval()
    with torch.no_grad():
        z0, _ = plain(rgb, depth)
    assert (z0 - want).abs().max() > 0.02


def test_a_prior_is_refused_without_sensor_depth_or_with_several_cameras():
    with pytest.raises(ConfigError, match="training.prior: must be none with use_depth: false"):
        TrainConfig.from_dict({"prior": "cup_min_channel", "use_depth": False})
    with pytest.raises(ValueError, match="prior cup_min_residual needs"):
        build_network(prior="cup_min_residual")  # no focal length
    recs = [{"intrinsics": {"fx": 135.0}, "width": 128}, {"intrinsics": {"fx": 600.0}, "width": 640}]
    with pytest.raises(DataError, match="cameras differ"):
        focal_px(recs, (64, 64))
    assert focal_px(recs[:1], (32, 32)) == pytest.approx(135.0 / 4)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return synthetic_store(tmp_path_factory.mktemp("pokes"), 40, 32, 4)


@pytest.mark.parametrize("prior", ["cup_min_channel", "cup_min_residual"])
def test_a_model_file_keeps_the_prior_it_learnt_through(store, tmp_path, prior):
    cfg = TrainConfig(**QUICK, prior=prior)
    res = train(store, cfg, tmp_path / "run", registry=False, progress=False)
    assert res["status"] == "trained" and res["metrics"]["val_rmse_mm"] is not None
    net, header = load_model(tmp_path / "run" / "model.pt")
    assert header["net"]["prior"] == prior
    assert header["net"]["prior_fx_px"] == pytest.approx(1.05 * 32)  # the store's fx (32 px, native)
    torch.manual_seed(cfg.seed)  # the run's initial weights
    init = build_network("small", depth_ref=0.85, prior=prior, prior_fx_px=header["net"]["prior_fx_px"])
    if prior == "cup_min_channel":  # the prior's two input channels were trained
        w, w0 = net.depth_encoder.body.conv1.weight, init.depth_encoder.body.conv1.weight
        assert w.shape[1] == 4 and (w[:, 2:] - w0[:, 2:]).abs().max() > 1e-4
    else:  # the residual head left zero
        assert init.head_z.weight.abs().max() == 0 and net.head_z.weight.abs().max() > 1e-4
