"""Training: settings, outputs, resuming, the headless entry point, `cell train`/`cell predict`, DDP."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from cell.cli.main import main as cell_main
from cell.config import load_config
from conftest import ROOT
from model.config import ConfigError, TrainConfig, load_train_config
from model.inference import Predictor
from model.io import load_model
from model.synthetic import write_synthetic_store
from model.train import train
from store import Store

# One torch thread (conftest.torch_one_thread): two oversubscribe on a shared 2-core machine.
pytestmark = pytest.mark.usefixtures("torch_one_thread")

SIM = str(ROOT / "config" / "sim.yaml")
QUICK = dict(image_size=32, epochs=2, batch_size=16, num_workers=0, min_train=8, lr=3e-3)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    d = tmp_path_factory.mktemp("pokes")
    with Store.open(d, cell_id="synthetic") as s:
        write_synthetic_store(s, 100, width=32, height=32, pokes_per_episode=5)  # test: episodes 9, 19
    return d


def _states_equal(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_training_settings_are_read_from_a_cell_config():
    cfg = load_train_config(SIM)  # a whole cell config: its training: section (a TrainConfig itself)
    assert cfg == TrainConfig.from_dict(load_config(SIM).training.to_dict())


def test_bad_training_settings_are_each_named(tmp_path):
    bad = tmp_path / "t.yaml"
    bad.write_text("training: {lr: -1, loss: l1, bogus: 3}\n")
    with pytest.raises(ConfigError, match="training.bogus: unknown key"):
        load_train_config(bad)
    bad.write_text("lr: -1\nloss: l1\n")
    with pytest.raises(ConfigError) as err:
        load_train_config(bad)
    assert "training.lr: must be > 0" in str(err.value) and "training.loss: must be mdbp or lldbp" in str(err.value)


def test_a_training_run_writes_each_of_its_outputs(store, tmp_path, monkeypatch):
    import model.train as train_mod

    # a 2-epoch model does not beat this store's sensor: without the bar (tests/model/test_model_promotion_bar.py) it is promoted
    monkeypatch.setattr(train_mod, "baseline_bar", lambda *a, **k: {})
    out = tmp_path / "run"
    res = train(store, TrainConfig(**QUICK), out, registry=True, progress=False)
    assert res["status"] == "trained" and res["promoted"] and res["version"] == "v0001"
    m = res["metrics"]
    assert m["test_n"] == 10 and m["train_n"] + m["val_n"] == 90 and m["val_n"] > 0 and m["sensor_n"] == 10
    assert m["test_rmse_mm"] > 0 and m["sensor_rmse_mm"] > 0 and m["val_rmse_mm"] > 0 and m["val_by"] == "poke"
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2] and all(r["samples_per_s"] > 0 for r in rows)
    assert all(r["val_n"] == m["val_n"] and not any(k.startswith("test_") for k in r) for r in rows)
    assert json.loads((out / "status.json").read_text())["status"] == "trained"
    cur = json.loads((store / "registry" / "current.json").read_text())
    assert cur["version"] == "v0001" and {"val_rmse_mm", "test_rmse_mm", "sensor_rmse_mm", "test_n", "train_n"} <= set(cur["metrics"])
    meta = json.loads((store / "registry" / "v0001" / "meta.json").read_text())
    assert meta["data"][0]["max_id"] == 100 and meta["data"][0]["records"] == 100
    assert meta["data"][0]["train"] + meta["data"][0]["val"] == 90 and meta["data"][0]["val_by"] == "poke"
    p = Predictor.load(store)  # the promoted model, at full resolution
    with np.load(next((store / "frames").rglob("*.npz"))) as f:
        z, v = p.predict(f["rgb"], f["depth"])
    assert z.shape == v.shape == (32, 32) and np.isfinite(z).all() and (v > 0).all()


def test_an_interrupted_run_resumes_to_the_same_weights(store, tmp_path):
    cfg = TrainConfig(**{**QUICK, "epochs": 2, "cache": "never"})  # also the streaming data path
    train(store, cfg, tmp_path / "a", progress=False)
    first = train(store, cfg, tmp_path / "b", progress=False, stop_after_epochs=1)
    assert first["status"] == "interrupted" and not (tmp_path / "b" / "model.pt").exists()
    again = train(store, cfg, tmp_path / "b", progress=False)
    assert again["status"] == "trained"
    rows = [json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]
    a, _ = load_model(tmp_path / "a" / "model.pt")
    b, _ = load_model(tmp_path / "b" / "model.pt")
    assert _states_equal(a.state_dict(), b.state_dict())


def _run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "model.train", *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd, env={**os.environ, "PYTHONUNBUFFERED": "1"})


@pytest.mark.slow  # ~13 s of training subprocesses (the suite's budget)
def test_headless_entry_point_exit_statuses(store, tmp_path):
    sets = [x for k, v in QUICK.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    ok = _run_cli("--data", str(store), "--out", str(tmp_path / "o"), *sets, "--set", "epochs=1")
    assert ok.returncode == 0, ok.stderr
    last = json.loads(ok.stdout.strip().splitlines()[-1])
    assert last["status"] == "trained" and last["metrics"]["test_n"] == 10
    bad = _run_cli("--data", str(store), "--set", "lr=-1")
    assert bad.returncode == 2 and "training.lr" in json.loads(bad.stdout.strip().splitlines()[-1])["message"]
    empty = tmp_path / "empty"
    Store.open(empty, cell_id="x").close()
    none = _run_cli("--data", str(empty))
    assert none.returncode == 3 and "0 usable train-split pokes" in none.stderr
    assert json.loads((empty / "training" / "current" / "status.json").read_text())["exit_code"] == 3


def test_cell_predict_serves_what_cell_train_wrote(store, tmp_path, capsys):
    sets = [x for k, v in QUICK.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    assert cell_main(["train", "--data", str(store), "--config", SIM, "--out", str(tmp_path / "t"),
                      "--no-registry", *sets, "--set", "epochs=1"]) == 0
    assert "raw sensor RMSE" in capsys.readouterr().out
    with Store.open(store, readonly=True) as s:
        uid = next(s.records(split="test")).uid
    out = tmp_path / "pred"
    assert cell_main(["predict", "--model", str(tmp_path / "t"), "--data", str(store), "--record", uid,
                      "--out", str(out)]) == 0
    assert "label" in capsys.readouterr().out
    for name in ("depth.npy", "variance.npy", "depth.png", "uncertainty.png", "overlay.png", "panel.png"):
        assert (out / name).stat().st_size > 0
    assert np.load(out / "depth.npy").shape == (32, 32)
    assert cell_main(["predict", "--model", str(tmp_path / "t"), "--rgb", "nope.png", "--out", str(out)]) == 1
    assert "cannot read" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, store, out, dump):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world))
    torch.set_num_threads(1)  # one thread a rank, as torchrun sets OMP_NUM_THREADS=1: two ranks on two cores
    cfg = TrainConfig(**{**QUICK, "epochs": 3, "batch_size": 8, "device": "cpu"})
    train(store, cfg, out, progress=False,
          on_finish=lambda net: torch.save(net.state_dict(), f"{dump}/rank{rank}.pt"))


@pytest.mark.slow  # ~6 s, two training processes (the suite's budget)
def test_two_gloo_processes_learn_the_same_weights(store, tmp_path):
    torch.multiprocessing.spawn(_ddp_worker, args=(2, _free_port(), str(store), str(tmp_path / "ddp"), str(tmp_path)),
                                nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert _states_equal(a, b)
    rows = [json.loads(line) for line in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and rows[-1]["train_loss"] < rows[0]["train_loss"]


def test_the_model_kept_is_the_best_validation_epochs(store, tmp_path, monkeypatch):
    """restore_best: the validation RMSE falls, then rises; the saved model is epoch 2's weights, not the last's."""
    import model.train as mt
    real, seen, scores = mt.evaluate, {}, iter([30.0, 20.0, 25.0])

    def evaluate(net, data, *, cfg, device):
        m = real(net, data, cfg=cfg, device=device)
        m["val_rmse_mm"] = next(scores, m["val_rmse_mm"])
        seen[len(seen) + 1] = {k: v.clone() for k, v in net.state_dict().items()}
        return m
    monkeypatch.setattr(mt, "evaluate", evaluate)
    res = train(store, TrainConfig(**{**QUICK, "epochs": 3}), tmp_path / "best", progress=False)
    saved, _ = load_model(tmp_path / "best" / "model.pt", torch.device("cpu"))
    assert res["metrics"]["restored_epoch"] == 2 and res["metrics"]["val_rmse_mm"] == 20.0
    assert _states_equal(saved.state_dict(), seen[2]) and not _states_equal(saved.state_dict(), seen[3])
    scores = iter([10.0, 20.0, 30.0])
    res = train(store, TrainConfig(**{**QUICK, "epochs": 3, "restore_best": False, "seed": 1}), tmp_path / "last",
                progress=False)
    assert "restored_epoch" not in res["metrics"]  # (the scores ran out: the real evaluation's RMSE)


def test_patience_ends_a_plateaued_run_at_its_best_epoch(store, tmp_path, monkeypatch):
    """patience 2: validation RMSE 30, 20, 25, 21, ... stops after epoch 4 (two evaluations without a new
    best) of 8, a finished run (model.pt, status trained) with epoch 2's weights; patience 0 runs all epochs."""
    import model.train as mt
    real, seen = mt.evaluate, {}

    def scored(scores):
        it = iter(scores)

        def evaluate(net, data, *, cfg, device):
            m = real(net, data, cfg=cfg, device=device)
            m["val_rmse_mm"] = next(it)
            seen[len(seen) + 1] = {k: v.clone() for k, v in net.state_dict().items()}
            return m
        return evaluate
    monkeypatch.setattr(mt, "evaluate", scored([30.0, 20.0, 25.0, 21.0] + [22.0] * 4))
    out = tmp_path / "patient"
    res = train(store, TrainConfig(**{**QUICK, "epochs": 8, "patience": 2}), out, progress=False)
    assert res["status"] == "trained" and res["epochs_done"] == 4 and (out / "model.pt").is_file()
    assert res["metrics"]["restored_epoch"] == 2 and res["metrics"]["val_rmse_mm"] == 20.0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4]
    saved, _ = load_model(out / "model.pt", torch.device("cpu"))
    assert _states_equal(saved.state_dict(), seen[2])
    assert not mt.plateaued(rows[:3], 2) and mt.plateaued(rows, 2) and not mt.plateaued(rows, 0)
    seen.clear()
    monkeypatch.setattr(mt, "evaluate", scored([30.0, 20.0, 25.0, 21.0, 22.0, 23.0]))
    res = train(store, TrainConfig(**{**QUICK, "epochs": 6, "seed": 2}), tmp_path / "impatient", progress=False)
    assert res["epochs_done"] == 6


def test_data_info_shows_the_splits_training_reads(store, capsys):
    """`cell data info`: the validation split training carves out of the stored train split, beside the store's."""
    assert cell_main(["data", "info", str(store)]) == 0
    out = capsys.readouterr().out
    assert "train: 90 records" in out.replace("  ", " ") and "test : 10 records" in out
    line = next(x for x in out.splitlines() if "as training reads it" in x)
    train_n, val_n = (int(line.split(k)[1].split()[0].strip(",")) for k in ("train ", "validation "))
    assert train_n + val_n == 90 and 0 < val_n < 30 and "(by poke" in line and "test 10" in line
    assert cell_main(["data", "info", str(store), "--json"]) == 0
    t = json.loads(capsys.readouterr().out)["training_splits"]
    assert (t["train"], t["val"], t["test"], t["val_by"]) == (train_n, val_n, 10, "poke")
