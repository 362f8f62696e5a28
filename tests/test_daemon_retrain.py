"""The daemon's retraining hook with the real trainer: training runs in its own process while the cell
keeps poking, the promoted model is hot-loaded, and `cell status` reports its RMSE beside the sensor's."""

import signal
import subprocess
import sys
import time

from cell.control import ControlError, request
from conftest import ROOT, sim_dict, write_config


def test_daemon_trains_promotes_and_hot_loads(tmp_path):
    d = sim_dict()
    d["camera"].update(width=64, height=64, intrinsics={"fx": 67.5, "fy": 67.5, "ppx": 31.5, "ppy": 31.5})
    d["cell"]["data_dir"] = str(tmp_path / "data")
    d["sim"].update(n_items=[3, 4], auto_reset_after_swaps=1)
    # promoted whatever its RMSE: a 2-epoch model at 16 px does not beat the sensor (tests/test_model_promotion_bar.py)
    d["retrain"].update(enabled=True, every=450, command=["{python}", "-m", "model.train", "--data", "{data}", "--registry",
                                                          "--config", "{config}", "--promote", "always"])
    d["training"].update(epochs=2, image_size=16, num_workers=0, min_train=8)
    p = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", "--config", str(write_config(tmp_path, d))],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        end, s, picks_while_training = time.time() + 240, {}, set()
        while time.time() < end:
            try:
                s = request(tmp_path / "data", "status")
            except ControlError:
                s = {}
            if s.get("retrain", {}).get("running"):
                picks_while_training.add(s["picks"])
            if s.get("model_loaded"):
                break
            time.sleep(0.2)
        assert s.get("model_loaded") == "v0001", s
        assert len(picks_while_training) > 1  # the loop kept poking while the model trained
        m = s["retrain"]["model_metrics"]
        assert m["val_n"] > 0 and m["val_rmse_mm"] > 0  # what promoted it
        assert m["test_n"] > 0 and m["test_rmse_mm"] > 0 and m["sensor_rmse_mm"] > 0  # the report
        out = subprocess.run([sys.executable, "-m", "cell.cli", "status", "--data", str(tmp_path / "data")],
                             capture_output=True, text=True, cwd=ROOT)
        assert "model v0001: validation RMSE" in out.stdout and "test RMSE" in out.stdout and "raw sensor" in out.stdout
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(30)
