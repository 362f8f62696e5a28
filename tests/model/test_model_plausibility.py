"""The cell's geometry in the network: readings it rules out are holes for the encoder, the reference and the prior;
its maps as input channels, flipped with an augmentation's flips; training on stores with and without the meta."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import synthetic_store
from model.config import TrainConfig
from model.geometry import META_KEY, CellGeometry
from model.io import load_model, save_model
from model.network import GEOMETRY_CHANNELS, build_network
from model.synthetic import CAMERA_HEIGHT, synthetic_geometry
from model.train import train

pytestmark = pytest.mark.usefixtures("torch_one_thread")
QUICK = dict(image_size=32, epochs=1, batch_size=16, num_workers=0, min_train=8, lr=3e-3)
T_DOWN = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, CAMERA_HEIGHT], [0, 0, 0, 1]])  # model.synthetic's camera


def geometry_net(size: int = 32, **kw) -> torch.nn.Module:
    cam = {"fx": 1.05 * size, "fy": 1.05 * size, "ppx": (size - 1) / 2, "ppy": (size - 1) / 2, "width": size, "height": size}
    torch.manual_seed(0)
    return build_network("small", depth_ref=0.85, geometry=synthetic_geometry(size).to_meta(), camera=cam, **kw).eval()


def test_a_mirror_reading_is_a_hole_for_everything_the_network_reads():
    net = geometry_net(plausibility=True, prior="cup_min_residual", prior_fx_px=1.05 * 32)
    rgb = torch.randint(0, 255, (1, 3, 32, 32), dtype=torch.uint8)
    depth = torch.full((1, 1, 32, 32), 0.85)
    mirror, hole = depth.clone(), depth.clone()
    mirror[0, 0, 10:13, 10:13] = 3.0  # 2 m behind the floor
    hole[0, 0, 10:13, 10:13] = torch.nan
    with torch.no_grad():
        z_m, _ = net(rgb, mirror)
        z_h, _ = net(rgb, hole)
        plain = build_network("small", depth_ref=0.85, prior="cup_min_residual", prior_fx_px=1.05 * 32).eval()
        plain.load_state_dict(net.state_dict())
        z_p, _ = plain(rgb, mirror)
    assert torch.equal(z_m, z_h)  # the mirror counts as a hole, for the prior and the encoder alike
    assert not torch.allclose(z_p, z_h)  # without the geometry it does not


def test_near_readings_above_the_tallest_item_are_holes_too():
    net = geometry_net(plausibility=True)
    d = torch.tensor([[[[0.9, 0.7, 0.65, 0.2]]]])  # floor; 0.2 m up (the tallest item); 0.25 m up; 0.7 m up
    u = torch.tensor([[[16.0, 16.0, 16.0, 16.0]]])
    m = net.maps(32, 32, "cpu")
    near, far = float(m["near"][0, 0, 16, 16]), float(m["far"][0, 0, 16, 16])
    assert near == pytest.approx(0.7, abs=1e-5) and far == pytest.approx(0.9, abs=1e-5)
    from model.geometry import plausible

    out = plausible(d, torch.full_like(u, near)[:, None], torch.full_like(u, far)[:, None], net.cfg.plausible_margin)
    assert torch.isfinite(out).tolist() == [[[[True, True, False, False]]]]


def test_geometry_channels_follow_the_image_into_the_encoder():
    net = geometry_net(geometry_channels=True)
    assert net.depth_encoder.body.conv1.weight.shape[1] == 2 + GEOMETRY_CHANNELS
    m = net.maps(32, 32, "cpu")
    flip = torch.tensor([[True, False], [False, False]])
    f = net.maps(32, 32, "cpu", flip=flip)
    assert torch.equal(f["ray_x"][0], m["ray_x"][0].flip(-1)) and torch.equal(f["ray_x"][1], m["ray_x"][0])
    assert float(m["ray_x"][0, 0, 0, 31]) > 0 > float(f["ray_x"][0, 0, 0, 31])
    crop = net.maps(8, 8, "cpu", origin=torch.tensor([[4, 6]]))
    assert torch.equal(crop["surface"][0, 0], m["surface"][0, 0, 6:14, 4:12])  # a native crop's maps are the frame's
    rgb = torch.randint(0, 255, (2, 3, 32, 32), dtype=torch.uint8)
    z, v = net(rgb, torch.full((2, 1, 32, 32), 0.85), flip=flip)
    assert z.shape == (2, 1, 32, 32) and torch.isfinite(z).all()


def test_a_model_file_keeps_its_geometry(tmp_path):
    net = geometry_net(plausibility=True, geometry_channels=True)
    save_model(tmp_path / "m.pt", net, (32, 32))
    back, header = load_model(tmp_path / "m.pt")
    assert header["net"]["geometry"]["bins"]["A"]["half_xy"] == net.cfg.geometry["bins"]["A"]["half_xy"]
    rgb, d = torch.randint(0, 255, (1, 3, 32, 32), dtype=torch.uint8), torch.full((1, 1, 32, 32), 3.0)
    with torch.no_grad():
        assert torch.equal(net(rgb, d)[0], back(rgb, d)[0])


def test_the_network_refuses_geometry_without_a_camera():
    with pytest.raises(ValueError, match="geometry"):
        build_network("small", plausibility=True)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    from store import Store

    plain = synthetic_store(tmp_path_factory.mktemp("plain"), 40, 32, 4)
    meta = synthetic_store(tmp_path_factory.mktemp("meta"), 40, 32, 4)
    with Store.open(meta) as s:
        s.set_meta(META_KEY, synthetic_geometry(32).to_meta())
    return plain, meta


def test_training_on_a_store_with_geometry_keeps_it_in_the_model(stores, tmp_path):
    said = []
    res = train(stores[1], TrainConfig(**QUICK, geometry_channels=True), tmp_path / "run", registry=False,
                progress=False, log=said.append)
    assert res["status"] == "trained"
    _, header = load_model(tmp_path / "run" / "model.pt")
    net = header["net"]
    assert net["plausibility"] and net["geometry_channels"] and net["camera"]["width"] == 32
    assert np.allclose(net["geometry"]["T_base_cam"], T_DOWN)  # the records' pose
    assert any("plausibility mask and geometry channels from the cell's geometry" in m for m in said)


def test_a_store_without_geometry_trains_with_one_notice(stores, tmp_path):
    said = []
    res = train(stores[0], TrainConfig(**QUICK, geometry_channels=True), tmp_path / "run", registry=False,
                progress=False, log=said.append)
    assert res["status"] == "trained"
    _, header = load_model(tmp_path / "run" / "model.pt")
    assert header["net"]["geometry"] is None and not header["net"]["plausibility"]
    assert sum("no cell geometry" in m for m in said) == 1


def test_stores_of_two_geometries_train_without_geometry_with_a_reason(stores, tmp_path):
    from store import Store

    other = synthetic_store(tmp_path / "other", 20, 32, 4)
    g = synthetic_geometry(32)
    with Store.open(other) as s:
        s.set_meta(META_KEY, CellGeometry(g.bins, g.T_base_cam, 0.3).to_meta())
    said = []
    res = train([stores[1], other], TrainConfig(**QUICK), tmp_path / "run", registry=False, progress=False, log=said.append)
    assert res["status"] == "trained"
    assert load_model(tmp_path / "run" / "model.pt")[1]["net"]["geometry"] is None
    assert sum("no cell geometry" in m and "differ" in m for m in said) == 1
