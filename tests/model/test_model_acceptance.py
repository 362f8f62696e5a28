"""Does DbP learn depth from pokes? A small model trained here must beat the raw sensor at the test grasp
pixels, and discarding its most uncertain 20 % of test points must lower its RMSE.

The default run uses synthetic pokes (model/synthetic.py: flat boxes under a biased, noisy, holey sensor
that sees through transparent items; NOT the simulated cell) so that it takes seconds. The slow variant
collects adversarial pokes with the simulated cell (`cell run` on config/sim.yaml with the adversarial
item set) and trains on those.
"""

import subprocess
import sys

import pytest
import yaml

from conftest import ROOT
from model.config import TrainConfig
from model.synthetic import write_synthetic_store
from model.train import train
from store import Store

# One torch thread (conftest.torch_one_thread): two oversubscribe on a shared 2-core machine.
pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _check(m: dict, ratio: float) -> None:
    assert m["test_rmse_mm"] < ratio * m["sensor_rmse_mm"], m
    assert m["test_rmse_mm_discard20"] < m["test_rmse_mm"], m  # the variance ranks the errors


def test_beats_the_sensor_on_synthetic_adversarial_pokes(tmp_path):
    with Store.open(tmp_path / "data", cell_id="synthetic") as s:
        write_synthetic_store(s, 400, width=32, height=32, adversarial=True, seed=0)
    cfg = TrainConfig(image_size=32, epochs=12, lr=3e-3, batch_size=32, num_workers=0, seed=0)
    m = train(tmp_path / "data", cfg, tmp_path / "run", progress=False)["metrics"]
    assert m["test_n"] == 40 and m["sensor_n"] == 40
    # measured: model 10.8 mm, sensor 20.7 mm; most of the model's error is within a pixel of an edge
    _check(m, ratio=0.7)


@pytest.mark.slow
def test_beats_the_sensor_on_the_simulated_cell(tmp_path):
    cfg = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())
    cfg["sim"].update(items=["config/items/adversarial.yaml"], n_items=[3, 5], auto_reset_after_swaps=1)
    cfg["cell"]["data_dir"] = str(tmp_path / "data")
    (tmp_path / "adv.yaml").write_text(yaml.safe_dump(cfg))
    subprocess.run([sys.executable, "-m", "cell.cli", "run", "--config", str(tmp_path / "adv.yaml"),
                    "--data", str(tmp_path / "data"), "--max-picks", "1200"], check=True, timeout=900,
                   capture_output=True, cwd=ROOT)
    tc = TrainConfig(image_size=64, epochs=10, lr=3e-3, num_workers=0, seed=0)
    m = train(tmp_path / "data", tc, tmp_path / "run", progress=False)["metrics"]
    assert m["test_n"] >= 50
    _check(m, ratio=0.5)
