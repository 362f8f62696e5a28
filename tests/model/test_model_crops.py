"""Training on crops around the poke at the native resolution, evaluating whole native frames.

`test_a_crop_sees_what_the_whole_frame_sees_at_g` measures how close a crop's output at g is to the whole
frame's: with a random small network (BatchNorm statistics from the frames, a depth head scaled up so its
output varies by centimetres) on 128 px frames, the median |crop - whole| at g relative to the spread of the
whole-frame output is about 0.04 (32 px crops), 0.002-0.01 (64 px), 0.001-0.005 (96 px) with stride-aligned
origins, and 0.07 at any size without the alignment. A network trained on whole 128 px frames of a synthetic
store (400 pokes, 6 epochs) gave medians of 0.9 / 0.4 / 0.2 mm and 90th percentiles of 10 / 2.8 / 1.5 mm for
32 / 64 / 96 px aligned crops, and its validation RMSE was the same on 64 px crops as on whole frames (13.8
against 14.3 mm). The converse does not hold: networks trained on 64 px crops of that store reached 15.5 /
19.1 mm on validation crops but 23.6 / 24.6 mm on whole frames (two seeds; whole-frame training 14.3 / 15.2),
also with the context outside the crop blanked: they learn the crop's padding. Hence no default crop: crops
must be large against the trunk's stride-32 levels, which pays at frames well above 128 px.
"""

import numpy as np
import pytest
import torch

from conftest import synthetic_store
from model.config import TrainConfig
from model.data import crop_batch, crop_origins, normalise_pixels
from model.io import load_model
from model.losses import gather_at
from model.network import build_network
from model.synthetic import render_scene
from model.train import train

S = 128


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    scenes = [render_scene(rng, S, S) for _ in range(6)]
    rgb = torch.from_numpy(np.stack([s["rgb"] for s in scenes])).permute(0, 3, 1, 2).contiguous()
    depth = torch.from_numpy(np.stack([s["depth"] for s in scenes]))[:, None]
    return rgb, depth


def _g(u, v, w=S, h=S):
    gx, gy = normalise_pixels(np.asarray(u, float), np.asarray(v, float), w, h)
    return torch.tensor(np.stack([gx, gy], 1), dtype=torch.float32)


def test_crops_are_jittered_windows_of_the_frame_around_g(frames):
    rgb, depth = frames
    b = len(rgb)
    gen = torch.Generator().manual_seed(0)
    u = np.array([3.2, 20.0, 64.5, 100.0, 124.9, 60.0])
    v = np.array([64.0, 3.0, 64.5, 127.0, 10.0, 90.0])
    seen = set()
    for _ in range(20):
        out = crop_batch({"rgb": rgb, "depth": depth, "g": _g(u, v), "z": torch.zeros(b)}, 64, gen)
        assert out["rgb"].shape == (b, 3, 64, 64) and out["depth"].shape == (b, 1, 64, 64) and "z" in out
        uc = (out["g"][:, 0] + 1) * 64 / 2 - 0.5
        vc = (out["g"][:, 1] + 1) * 64 / 2 - 0.5
        for i in range(b):
            x0, y0 = round(u[i] - float(uc[i])), round(v[i] - float(vc[i]))
            assert 0 <= x0 <= S - 64 and 0 <= y0 <= S - 64 and x0 % 32 == 0 and y0 % 32 == 0
            assert torch.equal(out["rgb"][i], rgb[i, :, y0:y0 + 64, x0:x0 + 64])  # the same pixels, g moved along
            # g stays a quarter crop from the crop's borders, except against the frame's own border
            for p, p0 in ((u[i], x0), (v[i], y0)):
                assert 16 <= round(p) - p0 <= 47 or p0 in (0, S - 64)
            seen.add((i, x0, y0))
        ref = build_network("small").reference(depth)
        torch.testing.assert_close(out["ref"], ref)  # the whole frames' reference, not the crops'
    # 64 px crops: one aligned origin keeps g a quarter crop inside, so g's place in the crop follows its place
    # on the stride grid (from poke to poke, not always the centre); 96 px crops have two or three to draw from
    assert len({(x, y) for i, x, y in seen if i == 2}) == 1
    assert len({round(float(p)) for p in uc}) > 3
    places = {tuple(crop_batch({"rgb": rgb, "depth": depth, "g": _g(u, v)}, 96, gen)["g"][2].tolist()) for _ in range(20)}
    assert len(places) > 1
    # a frame smaller than the crop along an axis is taken whole along it
    assert crop_origins(torch.tensor([5.0, 40.0]), 48, 64, gen).tolist() == [0, 0]


def test_a_crop_sees_what_the_whole_frame_sees_at_g(frames):
    rgb, depth = frames
    torch.manual_seed(0)
    net = build_network("small", depth_ref=0.85)
    with torch.no_grad():
        net.train()
        for _ in range(3):
            net(rgb, depth)  # BatchNorm statistics of these frames
        torch.nn.init.normal_(net.head_z.weight, std=1.0)  # an output that varies by centimetres
        net.eval()
        whole, _ = net(rgb, depth)
    spread = float(whole.std())
    rng = np.random.default_rng(1)
    gen = torch.Generator().manual_seed(1)
    u, v = rng.uniform(0, S, (2, 3, len(rgb)))

    def rel_error(crop, align):
        errs = []
        for k in range(3):
            g = _g(u[k], v[k])
            b = crop_batch({"rgb": rgb, "depth": depth, "g": g}, crop, gen, align=align)
            with torch.no_grad():
                z, _ = net(b["rgb"], b["depth"], ref=b["ref"])
            errs.append((gather_at(z, b["g"]) - gather_at(whole, g)).abs()[:, 0])
        return float(torch.cat(errs).median()) / spread

    e32, e64, e96, e64_unaligned = rel_error(32, 32), rel_error(64, 32), rel_error(96, 32), rel_error(64, 1)
    print(f"median |crop - whole| / spread: 32 px {e32:.3f}, 64 px {e64:.3f}, 96 px {e96:.3f}; "
          f"64 px unaligned {e64_unaligned:.3f} (spread {1000 * spread:.1f} mm)")
    assert spread > 0.005
    assert e64 < 0.03 and e96 < 0.03
    assert e96 < e32 and e64 < e32  # the crop must reach past the receptive field
    assert e64_unaligned > 3 * e64  # the stride-32 grid: why crop origins are aligned


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return synthetic_store(tmp_path_factory.mktemp("pokes"), 40, 64, 4)


def test_crop_training_on_native_frames_is_the_same_cached_or_streamed(store, tmp_path):
    base = dict(image_size=32, crop_px=32, epochs=1, batch_size=16, num_workers=0, min_train=8, lr=3e-3)
    runs = {}
    for cache in ("always", "never"):
        res = train(store, TrainConfig(**base, cache=cache), tmp_path / cache, registry=False, progress=False)
        assert res["status"] == "trained"
        runs[cache] = res
    a, ha = load_model(tmp_path / "always" / "model.pt")
    b, _ = load_model(tmp_path / "never" / "model.pt")
    assert ha["input_size"] == [64, 64]  # native: image_size is not used with crops
    for k, t in a.state_dict().items():
        torch.testing.assert_close(t, b.state_dict()[k], rtol=1e-4, atol=1e-5, msg=k)
    m = runs["always"]["metrics"]
    assert m["test_n"] == 4 and m["test_rmse_mm"] > 0  # whole native frames, every test poke
    assert m["val_rmse_mm"] == pytest.approx(runs["never"]["metrics"]["val_rmse_mm"], rel=1e-3)
