"""The validation split: carved from the training episodes at read time, used for every choice (the
per-epoch evaluation, promotion), while the test split is read once, after training, for the report."""

import os
from collections import Counter

import pytest

import model.data as data_mod
import model.train as train_mod
import store.splits as splits_mod
from cell.cli import main as cell_main
from cell.config import load_config
from cell.daemon import Daemon
from conftest import instant_dict, synthetic_store, write_config
from model.config import TrainConfig
from model.data import DataError, PokeDataset, read_records
from model.registry import Registry
from model.synthetic import synthetic_records, write_synthetic_store
from store import Store, split_for_episode
from store.splits import (
    VAL_EPISODE_RESIDUE,
    VAL_MIN_EPISODES,
    VAL_MIN_POKES,
    VAL_POKE_FRACTION,
    split_of,
    val_by_episode,
)

TINY = dict(image_size=16, epochs=1, batch_size=64, num_workers=0, min_train=8, lr=3e-3)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _records(pokes_per_episode: int, episodes: int) -> list[dict]:
    return [{"uid": f"e{e}p{i}", "episode": e, "split": split_for_episode(e)}
            for e in range(episodes) for i in range(pokes_per_episode)]


def _splits(records):
    by_episode = val_by_episode(records)
    return by_episode, [split_of(r, by_episode) for r in records]


def test_the_split_is_by_poke_until_there_are_enough_validation_episodes():
    # Two validation episodes (8, 18): too few scenes to judge on, so ~15 % of the training pokes by uid.
    recs = _records(40, 2 * 10)
    by_episode, splits = _splits(recs)
    assert not by_episode
    assert all(s == "test" for r, s in zip(recs, splits, strict=True) if r["split"] == "test")
    val = [r for r, s in zip(recs, splits, strict=True) if s == "val"]
    assert abs(len(val) / sum(r["split"] == "train" for r in recs) - VAL_POKE_FRACTION) < 0.04
    assert _splits(recs) == (by_episode, splits)  # deterministic: a hash of the uid, not Python's salted hash()
    # Enough validation episodes: whole episodes % 10 == 8, and no episode on both sides.
    recs = _records(VAL_MIN_POKES // VAL_MIN_EPISODES + 1, VAL_MIN_EPISODES * 10)
    by_episode, splits = _splits(recs)
    assert by_episode
    eps = {s: {r["episode"] for r, t in zip(recs, splits, strict=True) if t == s} for s in ("train", "val", "test")}
    assert eps["val"] == {e for e in range(VAL_MIN_EPISODES * 10) if e % 10 == VAL_EPISODE_RESIDUE}
    assert not eps["val"] & eps["train"] and not eps["test"] & (eps["train"] | eps["val"])
    # ... unless those episodes hold too few pokes to measure anything.
    assert not val_by_episode(_records(VAL_MIN_POKES // VAL_MIN_EPISODES - 1, VAL_MIN_EPISODES * 10))


@pytest.fixture(scope="module")
def episodes_store(tmp_path_factory):
    """150 synthetic pokes, 5 per episode: episodes 0..29, validation episodes 8, 18, 28 (15 pokes)."""
    return synthetic_store(tmp_path_factory.mktemp("episodes"), 150, 16, 5)


def test_val_and_train_never_share_a_poke_nor_at_the_episode_level_an_episode(episodes_store, monkeypatch):
    early = {s: PokeDataset(episodes_store, s, 16, max_ids={str(episodes_store): 100}) for s in ("train", "val", "test")}
    assert early["val"].val_by[str(episodes_store)] == "poke"  # episodes 0..19: two validation episodes
    uids = {s: {r["uid"] for r in ds.records} for s, ds in early.items()}
    assert uids["val"] and not uids["val"] & uids["train"] and not uids["test"] & (uids["train"] | uids["val"])
    assert len(uids["train"]) + len(uids["val"]) + len(uids["test"]) == 100
    assert {r["uid"] for r in read_records(episodes_store, "trainval", 100)} == uids["train"] | uids["val"]
    # A poke's split does not change as the store grows while the split is by poke.
    assert uids["val"] <= {r["uid"] for r in read_records(episodes_store, "val")}
    monkeypatch.setattr(splits_mod, "VAL_MIN_POKES", 10)  # 3 episodes of 5 pokes count as enough here
    full = {s: PokeDataset(episodes_store, s, 16) for s in ("train", "val")}
    assert full["val"].val_by[str(episodes_store)] == "episode" and len(full["val"]) == 15
    eps = {s: {r["episode"] for r in ds.records} for s, ds in full.items()}
    assert eps["val"] == {8, 18, 28} and not eps["val"] & eps["train"]
    snap = full["val"].snapshots()[0]
    assert (snap.val, snap.train, snap.val_by) == (15, 0, "episode")
    with pytest.raises(DataError, match="split 'validation': must be one of"):
        PokeDataset(episodes_store, "validation")


def test_training_never_reads_the_test_split_before_it_is_over(episodes_store, tmp_path, monkeypatch):
    events = []
    real_load, real_epoch = data_mod.load_frame, train_mod.train_one_epoch

    class SpyDataset(PokeDataset):
        def __init__(self, roots, split, *a, **k):
            events.append(("dataset", split))
            super().__init__(roots, split, *a, **k)

    def load_frame(rec):
        events.append(("frame", rec["split"]))
        return real_load(rec)

    def one_epoch(*a, **k):
        row = real_epoch(*a, **k)
        events.append(("epoch", row["epoch"]))
        return row

    monkeypatch.setattr(data_mod, "load_frame", load_frame)
    monkeypatch.setattr(train_mod, "PokeDataset", SpyDataset)
    monkeypatch.setattr(train_mod, "train_one_epoch", one_epoch)
    res = train_mod.train(episodes_store, TrainConfig(**{**TINY, "epochs": 2}), tmp_path / "run", progress=False)
    last_epoch = events.index(("epoch", 2))
    assert ("dataset", "test") not in events[:last_epoch] and ("frame", "test") not in events[:last_epoch]
    assert ("frame", "val") in events[:last_epoch]  # the per-epoch evaluation reads validation instead
    assert Counter(events[last_epoch:])[("frame", "test")] == res["metrics"]["test_n"] == 15  # read once, at the end
    rows = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 2 and all('"val_rmse_mm"' in r and '"test_' not in r for r in rows)


def test_promotion_compares_both_models_on_validation_pokes_neither_trained_on(tmp_path, monkeypatch):
    # tiny models do not beat the sensor: the comparison with the current model is tested without that bar
    # (tests/test_model_promotion_bar.py tests it)
    monkeypatch.setattr(train_mod, "baseline_bar", lambda *a, **k: {})
    data = tmp_path / "data"
    with Store.open(data, cell_id="synthetic") as s:
        write_synthetic_store(s, 100, width=16, height=16, pokes_per_episode=5)
    first = train_mod.train(data, TrainConfig(**TINY), tmp_path / "a", registry=True, progress=False)
    assert first["promoted"] and first["metrics"]["val_by"] == "poke"
    with Store.open(data, cell_id="synthetic") as s:  # ten more episodes (20..29): validation goes by episode
        for meta, rgb, depth, gt, seg in synthetic_records(50, width=16, height=16, pokes_per_episode=5, seed=1):
            s.append({**meta, "episode": meta["episode"] + 20}, rgb, depth, gt_depth=gt, gt_seg=seg)
    monkeypatch.setattr(splits_mod, "VAL_MIN_POKES", 10)
    second = train_mod.train(data, TrainConfig(**TINY), tmp_path / "b", registry=True, progress=False)
    assert second["metrics"]["val_by"] == "episode"
    meta = Registry(data).get(second["version"])
    # v0001 trained on the pokes of episodes 8 and 18 that its own split left in train: those are not compared.
    unseen = [r for r in read_records(data, "val") if r["id"] > 100 or split_of(r, False) == "val"]
    assert 0 < meta["comparison"]["n"] == len(unseen) < second["metrics"]["val_n"]
    assert meta["comparison"]["version"] == "v0001" and f"on the same {len(unseen)} validation pokes" in meta["reason"]


@pytest.fixture(scope="module")
def new_store(tmp_path_factory):
    """A brand-new store of ~300 pokes from the instant cell: one episode, so no test split at all."""
    tmp = tmp_path_factory.mktemp("new")
    cfg = load_config(write_config(tmp, instant_dict(tmp / "data")))
    with open(os.devnull, "w") as quiet:
        assert Daemon(cfg, max_picks=300, status_stream=quiet).run() == 0
    return tmp / "data"


def test_a_new_store_gets_a_promoted_model_from_cell_train(new_store, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(train_mod, "baseline_bar", lambda *a, **k: {})  # a 1-epoch model against the instant cell's sensor
    with Store.open(new_store, readonly=True) as s:
        assert len(s) == 300 and {r.episode for r in s.records()} == {0}
    sets = [x for k, v in TINY.items() for x in ("--set", f"{k}={v}")]
    assert cell_main(["train", "--data", str(new_store), "--out", str(tmp_path / "t"), "--quiet", *sets]) == 0
    out = capsys.readouterr().out
    assert "val: RMSE" in out and "split by poke" in out and "test: no test-split pokes yet" in out
    assert "registry: v0001 promoted (first model: val RMSE" in out
    assert cell_main(["predict", "--data", str(new_store), "--record", "1", "--out", str(tmp_path / "p")]) == 0
    assert (tmp_path / "p" / "depth.npy").stat().st_size > 0 and "label" in capsys.readouterr().out
