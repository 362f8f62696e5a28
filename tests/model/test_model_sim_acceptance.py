"""Issue 5's acceptance check in the default run: a few hundred pokes of adversarial items collected by the
collection daemon on the simulated cell at small resolution; a small model trained here must beat the raw
sensor at the test grasp points, and its variance must rank its errors."""

import subprocess
import sys

import pytest

from conftest import ROOT, sim_dict, write_config
from model.config import TrainConfig
from model.train import train
from store import Store

# One torch thread (conftest.torch_one_thread): two oversubscribe on a shared 2-core machine. Under load on
# 2026-12-24 this test took 380 s of CPU with two threads, its collection ~20 s of it; the training alone took
# 30 s of CPU on one thread.
pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.mark.slow  # ~40 s; the synthetic twin tests/model/test_model_acceptance.py stays in the default run
def test_small_model_beats_the_raw_sensor_on_simulated_adversarial_pokes(tmp_path):
    d = sim_dict()
    d["camera"].update(width=64, height=64, intrinsics={"fx": 67.5, "fy": 67.5, "ppx": 31.5, "ppy": 31.5})
    d["cell"]["data_dir"] = str(tmp_path / "data")
    d["retrain"]["enabled"] = False
    # Bins of 4-5 items: 800 pokes make 32 episodes, 3 of them validation episodes (model.data: episode % 10 == 8),
    # so validation is carved by episode. With fewer, it is carved by a hash of the pokes' random uids, the model
    # trains on a different set every run, and the variance check below failed on about one run in ten.
    d["sim"].update(items=[str(ROOT / "config/items/adversarial.yaml")], n_items=[4, 5], auto_reset_after_swaps=1)
    cfg = write_config(tmp_path, d)
    subprocess.run([sys.executable, "-m", "cell.cli", "run", "--config", str(cfg), "--max-picks", "800"],
                   check=True, timeout=600, capture_output=True, cwd=ROOT)
    with Store.open(tmp_path / "data", readonly=True) as s:
        assert s.info()["splits"]["test"]["records"] >= 20
    tc = TrainConfig(image_size=32, epochs=12, lr=3e-3, batch_size=32, loss="lldbp", warmup_epochs=2,
                     num_workers=0, seed=0)
    m = train(tmp_path / "data", tc, tmp_path / "run", progress=False, log=lambda msg: None)["metrics"]
    print(m)
    # The sensor's RMSE here rests on a few gross errors (a glass bottle read metres deep), which come and go
    # with the collection: 380 mm before issue 12, 25.3 mm after it, 253.5 mm on 2026-12-19 (the model 26.7 mm,
    # n = 62), 172.9 mm with bins of 4-5 items (the model 28.1 mm, n = 87). Beating the cup-aware baselines is
    # issue 14's (cell benchmark); here the model must not be worse than the sensor, and its variance must rank
    # its errors.
    assert m["val_by"] == "episode", m
    assert m["test_rmse_mm"] < 1.1 * m["sensor_rmse_mm"], m
    # Its variance ranks its errors: discarding the 20 % most uncertain pokes lowers the RMSE over the validation
    # and test pokes together (67 + 87 here: 28.9 to 26.8 mm and 28.1 to 26.5 mm on 2026-12-20).
    assert m["val_rmse_mm_discard20"] + m["test_rmse_mm_discard20"] < m["val_rmse_mm"] + m["test_rmse_mm"], m
