"""Promotion that means something (issue 24): a model is promoted only when it beats, on the same validation pokes,
both the current model and the best sensor baseline; the daemon's log and `cell status` say why one was not."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import instant_dict, synthetic_store, write_config
from model.baselines import Split, validation_baseline
from model.registry import Registry

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _metrics(model, base, n=50):
    return {"val_rmse_mm": model, "val_n": n, "val_baseline": "sls_gf_bc_masked", "val_baseline_rmse_mm": base,
            "val_baseline_model_rmse_mm": model, "val_baseline_n": n}


def test_a_model_the_sensor_beats_is_registered_but_not_promoted(tmp_path):
    f = tmp_path / "model.pt"
    f.write_bytes(b"weights")
    reg = Registry(tmp_path / "data")
    a = reg.register(f, {}, _metrics(43.1, 36.0, 89), [])
    assert not a["promoted"] and reg.current() is None
    assert a["reason"] == ("val RMSE 43.10 mm does not beat the best sensor baseline sls_gf_bc_masked's 36.00 mm "
                           "on the same 89 validation pokes")
    b = reg.register(f, {}, _metrics(30.0, 36.0), [])
    assert b["promoted"] and "first model" in b["reason"] and "beats the best sensor baseline" in b["reason"]
    # beating the sensor is not enough: the current model must be beaten too
    c = reg.register(f, {}, _metrics(31.0, 36.0), [])
    assert not c["promoted"] and "does not beat v0002" in c["reason"]
    # and beating the current model is not enough either
    d = reg.register(f, {}, _metrics(29.0, 28.0), [])
    assert not d["promoted"] and "best sensor baseline" in d["reason"]
    assert reg.register(f, {}, _metrics(29.0, 28.0), [], promote="always")["promoted"]  # an operator's choice stands


def test_the_bar_is_judged_on_the_models_own_validation_pokes():
    rng = np.random.default_rng(0)

    def split(n):
        z = rng.uniform(0.8, 0.9, n)
        depths = [np.full((8, 8), zi + 0.01, np.float32) for zi in z]  # the sensor reads 1 cm deep everywhere
        depths[0][:] = np.nan  # no reading at all near one poke
        return Split(depths, np.full((n, 2), 4.0), z, fx=np.full(n, 8.0), episodes=np.arange(n))

    train, val = split(30), split(20)
    z_hat = val.z + 0.005
    bar = validation_baseline(train, val, z_hat)
    assert "_bc" in bar["val_baseline"] and bar["val_baseline_rmse_mm"] < 1.0  # the bias-corrected sensor
    assert bar["val_baseline_n"] == 19  # the poke with no reading is left out of both
    assert bar["val_baseline_model_rmse_mm"] == pytest.approx(5.0, abs=1e-6)
    assert validation_baseline(train, Split([], np.zeros((0, 2)), np.zeros(0), fx=np.zeros(0)), np.zeros(0)) == {}


def test_a_model_worse_than_the_sensor_is_registered_not_promoted(tmp_path):
    from model.config import TrainConfig
    from model.train import train

    store = synthetic_store(tmp_path / "s", 60, 32, 4)  # opaque items: the sensor is within millimetres
    cfg = TrainConfig(image_size=32, epochs=1, batch_size=16, num_workers=0, min_train=8, lr=1e-4)
    res = train(store, cfg, tmp_path / "run", registry=True, progress=False)
    meta = Registry(store).get(res["version"])
    m = meta["metrics"]
    assert m["val_baseline"] and m["val_baseline_rmse_mm"] < m["val_baseline_model_rmse_mm"]
    assert not res["promoted"] and Registry(store).current() is None
    assert "does not beat the best sensor baseline" in res["reason"]


def test_the_daemon_reports_why_a_model_was_not_promoted(tmp_path, monkeypatch):
    from cell.config import load_config
    from cell.retrain import RetrainScheduler
    from conftest import META, frame
    from store import Store

    data = tmp_path / "data"
    f = tmp_path / "model.pt"
    f.write_bytes(b"weights")
    (tmp_path / "metrics.json").write_text(json.dumps(_metrics(43.1, 36.0, 89)))
    script = tmp_path / "trainer.py"  # a trainer that registers a model the sensor beats
    script.write_text("import json, pathlib, sys\nfrom model.registry import Registry\n"
                      "Registry(sys.argv[1]).register(sys.argv[2], {}, json.loads(pathlib.Path(sys.argv[3]).read_text()), [])\n")
    d = instant_dict(data)
    d["retrain"].update(enabled=True, every=1, command=["{python}", str(script), str(data), str(f), str(tmp_path / "metrics.json")])
    cfg = load_config(write_config(tmp_path, d))
    logged = []
    rgb, depth = frame()
    with Store.open(data, cell_id="c") as s:
        s.append(dict(META, episode=0), rgb, depth)
        r = RetrainScheduler(cfg, data, s, lambda event, **kw: logged.append((event, kw)))
        r.poll()
        r.proc.wait(60)
        r.poll()
        assert r.last["registered"] == "v0001" and r.last["promoted"] is False
        assert s.get_meta_json("retrain")["promotion"].startswith("val RMSE 43.10 mm does not beat the best sensor baseline")
    done = [kw for event, kw in logged if event == "retrain_done"]
    assert done and done[0]["promoted"] is False and "sls_gf_bc_masked" in done[0]["promotion"]

    from cell.cli.commands import run_cmds

    status = {"cell_id": "c", "state": "running", "picks": 1, "records": 1, "success_rate": 1.0, "picks_per_hour": 1.0,
              "pick_bin": "A", "place_bin": "B", "episode": 0, "swaps": 0, "retrain": r.status()}
    monkeypatch.setattr(run_cmds, "request", lambda *a, **k: dict(status))
    monkeypatch.setattr(run_cmds, "_cell_time_line", lambda s: "")

    monkeypatch.setattr(run_cmds, "data_dir_of", lambda args: data)
    import argparse
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        run_cmds._status(argparse.Namespace(json=False))
    assert "last retrain's model v0001: not promoted (val RMSE 43.10 mm does not beat the best sensor baseline" in buf.getvalue()
