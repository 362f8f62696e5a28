"""The model registry: versions, promotion only on a better validation RMSE, the atomic current pointer."""

import json

import pytest

from model.inference import NoModel, resolve_model_path
from model.registry import Registry, RegistryError


@pytest.fixture
def model_file(tmp_path):
    p = tmp_path / "model.pt"
    p.write_bytes(b"weights")
    return p


def _metrics(rmse, test=20.0):
    return {"val_rmse_mm": rmse, "val_n": 50, "test_rmse_mm": test, "sensor_rmse_mm": 30.0, "test_n": 40, "train_n": 310}


def test_promotes_only_a_better_validation_rmse(tmp_path, model_file):
    data = tmp_path / "data"
    data.mkdir()
    (data / "store.sqlite").touch()
    reg = Registry(data)
    assert reg.root == data / "registry" and reg.current() is None
    snap = [{"path": str(data), "max_id": 400, "records": 400, "train": 360, "test": 40}]
    a = reg.register(model_file, {"epochs": 3}, _metrics(12.0), snap)
    assert (a["version"], a["promoted"]) == ("v0001", True) and "first model" in a["reason"]
    b = reg.register(model_file, {"epochs": 3}, _metrics(12.5), snap)
    assert not b["promoted"] and "does not beat v0001" in b["reason"]
    assert reg.current()["version"] == "v0001"
    c = reg.register(model_file, {"epochs": 9}, _metrics(8.0, test=99.0), snap)  # the test RMSE decides nothing
    assert c["promoted"] and reg.current()["version"] == "v0003"
    d = reg.register(model_file, {}, {**_metrics(None, test=1.0), "val_n": 0}, snap)
    assert not d["promoted"] and "no validation RMSE" in d["reason"]
    # what the daemon reads: an atomic pointer with the metrics
    cur = json.loads((reg.root / "current.json").read_text())
    assert cur["version"] == "v0003" and cur["metrics"]["val_rmse_mm"] == 8.0
    assert cur["model"] == "v0003/model.pt" and (reg.root / cur["model"]).read_bytes() == b"weights"
    # versions keep their config, metrics and the data they saw
    meta = reg.get("v0002")
    assert meta["config"] == {"epochs": 3} and meta["data"] == snap and meta["max_ids"] == {str(data): 400}
    assert [v["version"] for v in reg.versions()] == ["v0001", "v0002", "v0003", "v0004"]
    assert len((reg.root / "history.jsonl").read_text().splitlines()) == 4
    assert not list(reg.root.glob("*.tmp"))


def test_a_forced_promotion_makes_a_worse_model_current(tmp_path, model_file):
    reg = Registry(tmp_path / "registry")
    reg.register(model_file, {}, _metrics(5.0), [])
    reg.register(model_file, {}, _metrics(9.0), [], promote="always")
    assert reg.current()["version"] == "v0002"
    with pytest.raises(ValueError, match="promote"):
        reg.register(model_file, {}, _metrics(1.0), [], promote="maybe")


def test_a_rollback_promotes_an_earlier_version(tmp_path, model_file):
    reg = Registry(tmp_path / "registry")
    reg.register(model_file, {}, _metrics(5.0), [])
    reg.register(model_file, {}, _metrics(9.0), [], promote="always")
    reg.promote("v0001")
    assert reg.current()["version"] == "v0001"
    with pytest.raises(RegistryError, match="no version v0009"):
        reg.promote("v0009")


def test_model_paths_resolve_from_data_dir_registry_or_file(tmp_path, model_file):
    data = tmp_path / "data"
    (data / "registry").mkdir(parents=True)
    with pytest.raises(NoModel, match="no promoted model"):
        resolve_model_path(data)
    Registry(data).register(model_file, {}, _metrics(3.0), [])
    want = data / "registry" / "v0001" / "model.pt"
    assert resolve_model_path(data) == want
    assert resolve_model_path(data / "registry") == want
    assert resolve_model_path(data / "registry" / "v0001") == want
    assert resolve_model_path(model_file) == model_file
    with pytest.raises(NoModel, match="no such"):
        resolve_model_path(tmp_path / "missing")


def test_a_version_from_before_the_validation_split_is_compared_on_its_test_rmse(tmp_path, model_file):
    reg = Registry(tmp_path / "registry")
    old = reg.register(model_file, {}, {"test_rmse_mm": 10.0, "test_n": 40}, [])  # as an old trainer wrote it
    assert old["promoted"] and "test RMSE 10.00" in old["reason"]
    worse = reg.register(model_file, {}, _metrics(11.0, test=5.0), [])
    assert not worse["promoted"] and "v0001's 10.00 mm (its test RMSE: it predates the validation split)" in worse["reason"]
    better = reg.register(model_file, {}, _metrics(9.0), [])
    assert better["promoted"] and reg.current()["version"] == "v0003"


def test_a_comparison_on_the_same_pokes_decides_over_the_recorded_metrics(tmp_path, model_file):
    reg = Registry(tmp_path / "registry")
    reg.register(model_file, {}, _metrics(6.0), [])  # a leaky (poke-level) number, hard to beat
    same = {"version": "v0001", "n": 30, "candidate_rmse_mm": 9.0, "current_rmse_mm": 9.5}
    b = reg.register(model_file, {}, _metrics(9.0), [], comparison=same)
    assert b["promoted"] and "on the same 30 validation pokes" in b["reason"] and b["comparison"] == same
    # The same comparison is about v0001, no longer the current version: the recorded metrics decide.
    c = reg.register(model_file, {}, _metrics(9.2), [], comparison=same)
    assert not c["promoted"] and "does not beat v0002's 9.00 mm" in c["reason"]
