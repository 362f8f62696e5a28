"""bench/train.py --runs: the recipe table of finished training runs, read from their work directories."""

import subprocess
import sys

import pytest

from conftest import ROOT, synthetic_store
from model.config import TrainConfig
from model.train import train

QUICK = dict(image_size=32, epochs=3, batch_size=16, num_workers=0, min_train=8, lr=3e-3)

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.mark.slow  # ~6 s, bench/train.py end to end (the suite's budget)
def test_the_recipe_table_reports_each_runs_figures(tmp_path):
    store = synthetic_store(tmp_path / "pokes", 60, 32, 5)
    val_n = set()
    for name, extra in (("r2", {}), ("log", {"var_target": "log_r2", "patience": 1})):
        res = train(store, TrainConfig(**QUICK, **extra), tmp_path / name, registry=False, progress=False)
        assert res["status"] == "trained"
        val_n.add(res["metrics"]["val_n"])
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "train.py"), "--device", "cpu", "--baseline", "--runs",
                          str(tmp_path / "r2"), str(tmp_path / "log")], capture_output=True, text=True, timeout=600,
                         cwd=ROOT, env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in out.stdout.splitlines() if line.startswith("| r2 ") or line.startswith("| log ")}
    assert set(rows) == {"r2", "log"}
    (val_n,) = val_n
    for name, cells in rows.items():
        run, kept = (int(x) for x in cells[1].split(" / "))
        assert 1 <= kept <= run <= 3 and cells[2] != "?" and float(cells[2]) >= 0 and int(cells[3]) == val_n, (name, cells)
        assert cells[4].split()[0] != "nan" and cells[8].endswith("%")
    assert rows["r2"][6].startswith("1.000 ")  # the paired ratio of the first run to itself
    # --baseline: the best fair sensor baseline by train RMSE, and each run's paired ratio to it on the same pokes
    (line,) = [x for x in out.stdout.splitlines() if x.startswith("best fair baseline (by train RMSE): ")]
    name = line.split(": ")[1].split(",")[0]
    assert name.startswith(("sls_", "prior_", "const_")) and f"on {val_n} pokes" in line
    for cells in rows.values():
        ratio, lo, hi = (float(x) for x in cells[9].replace("[", "").replace("]", "").replace(",", "").split())
        assert 0 < lo <= ratio <= hi
