"""`cell benchmark` end to end on a tiny preset: real collection on the simulated cell (training stores and a
separately seeded test collection), real training, intervals, the paired ratio and a learning curve."""

import json
import re

import pytest

from cell.benchmark import Preset, run_benchmark
from model.report import METHODS, validate_results

# A whole benchmark run, even a tiny one, takes 1.5-3 minutes on 2 cores: the slow run has it
# (`python -m pytest -m slow`); tests/test_stats.py and tests/test_eval_baselines.py cover its parts by default.
pytestmark = pytest.mark.slow

BASELINES = {"sls_raw", "sls_bc", "sls_bc_median", "sls_gf", "sls_gf_bc", "sls_gf_bc_median", "const_mean",
             "sls_image_median", "sls_image_median_bc", "sls_cup_min", "sls_cup_min_bc", "sls_cup_p10", "sls_cup_p10_bc",
             "sls_cup_median", "sls_cup_median_bc"}
# the daemon writes its geometry into the stores: every sensor row has a plausibility-masked twin, and the prior alone
BASELINES |= {f"{k}_masked" for k in BASELINES if k.startswith("sls_")} | {"prior_cup_min", "prior_cup_min_bc"}
DBP = {"mdbp_rgb", "lldbp_rgb", "mdbp_rgbd", "lldbp_rgbd"}
TINY = Preset(picks={"consumer": 300, "adversarial": 300}, camera_px=64, n_items=(3, 4), test_picks=60, test_episodes=4,
              seeds=2, rgb_seeds=1, ae_epochs=2, curve=(80,), bootstrap=300,
              workers=2,  # the side-by-side path the smoke preset takes on a CPU
              train=dict(backbone="small", image_size=16, epochs=1, batch_size=32, lr=3e-3, num_workers=0,
                         cache="always", min_train=8, warmup_epochs=1))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    messages = []
    results = run_benchmark(TINY, out, seed=0, say=messages.append)
    return out, results, messages


def _within(v, lo, hi):
    return lo is not None and hi is not None and lo <= v <= hi


def test_results_json_carries_n_intervals_and_the_paired_ratio(tiny):
    out, results, _ = tiny
    on_disk = json.loads((out / "results.json").read_text())
    validate_results(on_disk)
    assert on_disk == results
    assert set(on_disk["datasets"]) == {"consumer", "adversarial"}
    for ds, rows in on_disk["datasets"].items():
        data = on_disk["data"][ds]
        # The test pokes are the separately seeded test collection, not the training store's test split.
        assert data["test_store"].endswith(f"{ds}_test") and data["test_seed"] not in data["train_seeds"]
        assert data["test_n"] >= TINY.test_picks and data["test_episodes"] >= TINY.test_episodes
        assert set(rows) == BASELINES | DBP | {"autoencoder", "autoencoder_bc"} and set(rows) <= set(METHODS)
        for key, r in rows.items():
            assert 0 < r["n"] <= data["test_n"] and 0 < r["episodes"] <= data["test_episodes"], key
            assert _within(r["rmse_mm"], *r["rmse_ci_mm"]), (key, r["rmse_mm"], r["rmse_ci_mm"])
        for key in DBP | {"autoencoder", "const_mean"}:
            assert rows[key]["n"] == data["test_n"]  # models predict at every test poke
        for m in DBP:
            assert rows[m]["seeds"] == (2 if m.endswith("rgbd") else 1) and rows[m]["val_rmse_mm"] > 0
            assert len(rows[m]["per_seed_rmse_mm"]) == rows[m]["seeds"]
        assert rows["mdbp_rgbd"]["rmse_std_mm"] > 0  # two seeds differ
        assert rows["sls_gf"]["sigma_px"] > 0 and rows["sls_gf_bc"]["sigma_grid_px"] == [0.5, 128.0]
        p = on_disk["paired"][ds]
        assert p["dbp"] in {"mdbp_rgbd", "lldbp_rgbd"} and p["baseline"].startswith("sls_")
        assert p["dbp_chosen_by"].startswith("validation") and "train and validation" in p["baseline_chosen_by"]
        assert _within(p["ratio"], p["lo"], p["hi"]) and p["seeds"] == 2
        ratio = rows[p["dbp"]]["rmse_mm"] / rows[p["baseline"]]["rmse_mm"]
        assert p["ratio"] == pytest.approx(ratio, rel=0.05)  # on the pokes where both predict
        band = on_disk["discard"][ds]["lldbp_rgbd"]
        assert band["fractions"][0] == 0 and len(band["per_seed"]) == 2
        assert all(_within(*r) for r in band["per_seed"][0]["rmse"])
    # The adversarial set really is harder for the raw sensor.
    assert on_disk["datasets"]["adversarial"]["sls_raw"]["rmse_mm"] > on_disk["datasets"]["consumer"]["sls_raw"]["rmse_mm"]


def test_learning_curve_entries(tiny):
    _, results, _ = tiny
    for ds, c in results["learning_curve"].items():
        assert c["dbp"] == results["paired"][ds]["dbp"] and c["baseline"] == results["paired"][ds]["baseline"]
        sizes = [p["pokes"] for p in c["points"]]
        assert sizes[0] == TINY.curve[0] and sizes[-1] > sizes[0] and len(sizes) == 2
        assert c["points"][0]["train_n"] < c["points"][-1]["train_n"]
        for p in c["points"]:
            assert _within(*p["dbp"]) and _within(*p["baseline"])
        assert c["crossing_train_n"] is None or c["crossing_train_n"] in [p["train_n"] for p in c["points"]]
        # The full point is the main run's seed 0 with the main baseline row.
        assert c["points"][-1]["baseline"][0] == pytest.approx(results["datasets"][ds][c["baseline"]]["rmse_mm"])


def test_report_names_the_objectives_and_shows_the_figures(tiny):
    out, results, messages = tiny
    report = (out / "report.md").read_text()
    assert "| raw |" in report and "| M-DbP, RGB-D |" in report and "| cup min/BC |" in report
    assert "LL-DbP, RGB-D: the paper's Gaussian NLL (beta = 0), after 1 epoch(s) of J_Z alone: a warm-up schedule" in report
    assert "J_V reaches decoder, depth_encoder, head_v, rgb_encoder" in report and "not head_z" in report
    assert "Learning curve" in report and "95 % CI" in report and "Target: <= 0.90" in report
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(images) == 12  # per item set: signed errors, studentised, discard, Q-Q, learning curve, panel
    for rel in images:
        data = (out / rel).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert any("collecting" in m for m in messages) and any("benchmark done" in m for m in messages)


def test_a_rerun_reuses_collected_data_and_trained_models(tiny):
    out, _, _ = tiny
    from cell.bench_fit import JOB_FILE, run_job
    from cell.benchmark import collect
    msgs = []
    preset = Preset(picks={"consumer": 300}, camera_px=64, n_items=(3, 4), train={})
    collect(preset, "consumer", None, out / "data" / "consumer", 0, msgs.append)
    assert msgs == ["[consumer] 300 pokes already collected"]
    job_dir = out / "models" / "consumer" / "mdbp_rgbd_seed0"
    saved = json.loads((job_dir / JOB_FILE).read_text())["identity"]
    again = run_job("dbp", tuple(saved["roots"]), saved["cfg"], job_dir, None)
    assert again["reused"] is True
    changed = {**saved["cfg"], "epochs": 2}
    from cell.bench_fit import _identity, _reuse
    assert _reuse(job_dir, _identity("dbp", saved["roots"], changed)) is None  # other settings: trained again


def test_cell_eval_on_a_collected_store(tiny, tmp_path):
    import subprocess
    import sys

    from conftest import ROOT
    from model.config import TrainConfig
    from model.train import train
    out, _, _ = tiny
    data = out / "data" / "consumer"
    train(data, TrainConfig(image_size=16, epochs=1, num_workers=0), tmp_path / "run", registry=True, progress=False,
          log=lambda m: None)
    res = subprocess.run([sys.executable, "-m", "cell.cli", "eval", "--data", str(data), "--out", str(tmp_path / "ev")],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    results = json.loads((tmp_path / "ev" / "results.json").read_text())
    validate_results(results)
    (model,) = results["meta"]["models"]
    assert model["version"] == "v0001" and model["n"] == results["datasets"]["consumer"]["const_mean"]["n"]
    assert _within(model["rmse_mm"], *model["rmse_ci_mm"]) and model["episodes"] >= 1
    assert "model v0001" in res.stdout and "RMSE" in res.stdout and (tmp_path / "ev" / "figures" / "qq.png").is_file()
    bad = subprocess.run([sys.executable, "-m", "cell.cli", "eval", "--data", str(tmp_path), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "not a dataset store" in bad.stderr
