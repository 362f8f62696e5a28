"""Reading stores for training: selection, resizing, grasp-pixel geometry, augmentation, fleets, cache."""

import sqlite3

import numpy as np
import pytest
import torch

from model.data import (
    DataError,
    PokeDataset,
    TensorSet,
    augment,
    connect_ro,
    normalise_pixels,
    read_records,
    resize_depth,
    sensor_at,
    train_size,
)
from model.losses import gather_at
from model.synthetic import synthetic_records, write_synthetic_store
from store import Store


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("store")
    with Store.open(d, cell_id="synthetic") as s:
        write_synthetic_store(s, 60, width=48, height=40, pokes_per_episode=5)  # episodes 0..11
        meta, rgb, depth, gt, seg = next(synthetic_records(1, width=48, height=40, seed=5))
        s.append({**meta, "uid": "nocontact", "episode": 3, "reason": "travel_limit", "y": 0}, rgb, depth, gt, seg)
    return d


def test_read_records_selects_by_split_or_max_id_leaving_out_no_contact_stops(store_dir):
    train, val, test = (read_records(store_dir, s) for s in ("train", "val", "test"))
    assert len(train) + len(val) + len(test) == 60 and val  # the travel_limit stop is left out
    assert {r["episode"] for r in test} == {9}
    assert all(r["uid"] != "nocontact" for r in train + val)
    assert len(read_records(store_dir, "trainval", exclude_reasons=())) == len(train) + len(val) + 1
    assert [r["id"] for r in read_records(store_dir, None, max_id=10)] == list(range(1, 11))


def test_store_is_opened_read_only(store_dir):
    conn = connect_ro(store_dir)
    with pytest.raises(sqlite3.OperationalError, match="readonly"):
        conn.execute("DELETE FROM records")
    conn.close()
    with pytest.raises(DataError, match="not a dataset store"):
        PokeDataset(store_dir / "nope", "train")


def test_a_resized_sample_keeps_g_on_the_same_point(store_dir):
    ds = PokeDataset(store_dir, "train", image_size=24)
    assert ds.size == train_size(48, 40, 24) == (20, 24)  # the camera's aspect ratio
    s, rec = ds[0], ds.records[0]
    assert s["rgb"].shape == (3, 20, 24) and s["rgb"].dtype == torch.uint8
    assert s["depth"].shape == (1, 20, 24) and s["z"].item() == pytest.approx(rec["z_cam"])
    assert s["g"].tolist() == pytest.approx(list(normalise_pixels(rec["g_u"], rec["g_v"], 48, 40)))
    # A map holding each pixel's own column index, sampled at g, gives g's column at that resolution.
    for h, w in ((40, 48), (20, 24)):
        cols = torch.arange(w, dtype=torch.float32).expand(1, 1, h, w)
        got = gather_at(cols, s["g"][None])[0, 0].item()
        want = (rec["g_u"] + 0.5) * w / 48 - 0.5
        assert got == pytest.approx(min(max(want, 0), w - 1), abs=1e-4)


def test_depth_resizing_does_not_bleed_holes():
    d = torch.full((1, 1, 8, 8), 0.5)
    d[..., :, :4] = float("nan")
    d[..., 0, 4] = 0.0  # 0 is a hole too
    out = resize_depth(d, (4, 4))
    assert torch.isnan(out[..., :, :2]).all()
    ok = out[..., :, 2:]
    assert torch.allclose(ok[torch.isfinite(ok)], torch.tensor(0.5))
    assert torch.isfinite(ok).sum() >= 7


def test_sensor_at_reads_the_pixel_or_the_nearest_valid_ring():
    d = np.full((5, 5), np.nan, np.float32)
    assert np.isnan(sensor_at(d, 2, 2))
    d[2, 4], d[0, 0] = 1.0, 3.0
    assert sensor_at(d, 2.2, 1.8) == pytest.approx(2.0)  # ring 2 holds both
    d[2, 2] = 0.7
    assert sensor_at(d, 2.4, 2.4) == pytest.approx(0.7)


def _train_batch(store_dir):
    ts = TensorSet.from_dataset(PokeDataset(store_dir, "train", image_size=24))
    return next(ts.batches(torch.arange(len(ts)), 32))


def test_flips_move_g_with_the_image(store_dir):
    batch = _train_batch(store_dir)
    before_d = gather_at(torch.nan_to_num(batch["depth"]), batch["g"])
    before_rgb = gather_at(batch["rgb"].float() / 255, batch["g"])
    out = augment(batch, torch.Generator().manual_seed(1), flips=True, jitter=0.0)
    assert not torch.equal(out["g"], batch["g"])  # some samples were flipped
    assert torch.allclose(gather_at(torch.nan_to_num(out["depth"]), out["g"]), before_d, atol=1e-5)
    assert torch.allclose(gather_at(out["rgb"], out["g"]), before_rgb, atol=1e-5)


def test_jitter_touches_rgb_only(store_dir):
    batch = _train_batch(store_dir)
    jit = augment(batch, torch.Generator().manual_seed(1), flips=False, jitter=0.3)
    assert torch.equal(jit["depth"].nan_to_num(), batch["depth"].nan_to_num()) and torch.equal(jit["g"], batch["g"])
    assert not torch.allclose(jit["rgb"], batch["rgb"].float() / 255)
    assert 0 <= jit["rgb"].min() and jit["rgb"].max() <= 1


def test_a_fleet_dataset_reads_several_stores_into_one_cache(store_dir, tmp_path):
    other = tmp_path / "other"
    with Store.open(other, cell_id="b") as s:
        write_synthetic_store(s, 12, width=48, height=40, seed=3, pokes_per_episode=2)
    ds = PokeDataset([store_dir, other], "train", image_size=24)
    assert len(ds) == len(read_records(store_dir, "train")) + len(read_records(other, "train"))
    snaps = {s.path: s for s in ds.snapshots()}
    assert snaps[str(other)].max_id == 12 and snaps[str(other)].records == len(read_records(other, "train"))
    ts = TensorSet.from_dataset(ds, batch_size=7)
    i = len(ds) - 1
    for k in ("rgb", "g", "z", "y", "sensor"):
        assert torch.equal(ts.t[k][i], ds[i][k])
    assert torch.equal(torch.isnan(ts.t["depth"][i]), torch.isnan(ds[i]["depth"]))
