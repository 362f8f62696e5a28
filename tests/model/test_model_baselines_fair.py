"""Fair baselines (issue 24): plausibility-masked twins of the sensor rows, the prior alone, and a best-of that
includes the constant."""

from __future__ import annotations

import numpy as np
import pytest

from cell.evaluation.bench_eval import best_baseline
from conftest import synthetic_store
from model.baselines import Split, prior_at_points, sensor_baselines, split_from_records
from model.geometry import META_KEY, BinBox, CellGeometry, geometry_maps, native_grid, plausible_np
from model.synthetic import synthetic_geometry

T_DOWN = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.9], [0, 0, 0, 1]])
GEOM = CellGeometry({"A": BinBox(0.0, 0.0, 0.3, 0.3, 0.0, 0.0, 0.12)}, T_DOWN, 0.2)  # a bin wider than the view
INTR = {"fx": 16.0, "fy": 16.0, "ppx": 7.5, "ppy": 7.5}


def mirror_split(seed: int, n: int = 40) -> Split:
    """Straight down on a floor 0.9 m away with items 0-10 cm tall; a third of the frames read a mirror (2-4 m) under g."""
    rng = np.random.default_rng(seed)
    u, v = native_grid(16, 16)
    maps = {k: m[0] for k, m in geometry_maps(GEOM, INTR, u, v).items()}
    depths, g, z = [], [], []
    for i in range(n):
        h = rng.uniform(0, 0.1)
        d = np.full((16, 16), 0.9 - h, np.float32) + rng.normal(0, 0.002, (16, 16)).astype(np.float32)
        if i % 3 == 0:
            d[6:10, 6:10] = rng.uniform(2, 4)
        depths.append(d)
        g.append((7.5, 7.5))
        z.append(0.9 - h)
    return Split(depths, np.array(g), np.array(z), fx=np.full(n, 16.0), episodes=np.arange(n) // 4,
                 masked=[plausible_np(d, maps) for d in depths])


def test_a_masked_baseline_beats_the_unmasked_one_on_mirror_readings():
    rows = sensor_baselines(mirror_split(0), mirror_split(1), sigmas=(0.5, 1.0, 2.0, 4.0))
    assert rows["sls_raw"]["rmse_mm"] > 500  # mirror depths 1-3 m off
    assert rows["sls_raw_masked"]["rmse_mm"] < 30  # the masked pixels' holes take their ring's floor-level readings
    for k in ("sls_bc", "sls_gf_bc", "sls_cup_min", "sls_cup_min_bc"):
        assert rows[f"{k}_masked"]["rmse_mm"] < rows[k]["rmse_mm"] / 10, k
        assert rows[f"{k}_masked"]["plausibility"] == "masked"
    assert rows["prior_cup_min"]["rmse_mm"] < 30 and "bias_correction_mm" in rows["prior_cup_min_bc"]
    assert rows["const_mean"]["n"] == 40


def test_without_masked_depths_there_are_no_masked_rows():
    s = mirror_split(0)
    s.masked = None
    rows = sensor_baselines(s, mirror_split(1), sigmas=(1.0,))
    assert not [k for k in rows if k.endswith("_masked") or k.startswith("prior_")]


def test_the_prior_alone_is_the_footprint_minimum_with_the_median_as_fallback():
    d = np.full((16, 16), 0.9, np.float32)
    d[8, 9] = 0.8  # one pixel right of g
    s = Split([d], np.array([[8.0, 8.0]]), np.array([0.8]), fx=np.array([160.0]))  # the disc: r = 160 * 0.017 / 0.9 = 3 px
    assert prior_at_points(s)[0] == pytest.approx(0.8)
    holes = np.full((16, 16), np.nan, np.float32)
    holes[0, 0], holes[0, 1] = 0.9, 1.0
    s = Split([holes], np.array([[10.0, 10.0]]), np.array([0.8]), fx=np.array([160.0]))
    assert prior_at_points(s)[0] == pytest.approx(0.95)  # the image's median


def test_the_best_baseline_is_chosen_among_every_row_the_constant_included():
    rows = {"sls_raw": {"train_rmse_mm": 400.0, "val_rmse_mm": 450.0}, "sls_raw_masked": {"train_rmse_mm": 60.0, "val_rmse_mm": 70.0},
            "const_mean": {"train_rmse_mm": 50.0, "val_rmse_mm": 55.0}, "prior_cup_min": {"train_rmse_mm": 52.0, "val_rmse_mm": 58.0},
            "mdbp_rgbd": {"train_rmse_mm": 1.0, "val_rmse_mm": 1.0}}
    assert best_baseline(rows, 100, 20)[0] == "const_mean"
    rows["prior_cup_min"] = {"train_rmse_mm": 40.0, "val_rmse_mm": 50.0}
    assert best_baseline(rows, 100, 20)[0] == "prior_cup_min"


def test_split_from_records_masks_with_each_records_camera(tmp_path):
    from model.data import read_records
    from store import Store

    root = synthetic_store(tmp_path / "s", 12, 32, 4)
    geom = synthetic_geometry(32)
    with Store.open(root) as st:
        st.set_meta(META_KEY, geom.to_meta())
    recs = read_records(root, None)
    s = split_from_records(recs, geom)
    assert len(s.masked) == len(s.depths) == 12
    # synthetic frames: floor 0.9 m and items up to 9 cm: every reading of them is plausible, the masked maps the same
    both = [(np.isfinite(a) == np.isfinite(b)).mean() for a, b in zip(s.depths, s.masked)]
    assert min(both) == 1.0
    # a geometry whose bin is narrower than the scene's: the rays meeting its walls (a ring 7.5-8.6 px from the
    # centre) read the scene's floor behind them
    narrow = split_from_records(recs, CellGeometry({"A": BinBox(0.0, 0.0, 0.2, 0.2, 0.0, 0.0, 0.12)}, geom.T_base_cam, 0.2))
    assert max((np.isfinite(a) != np.isfinite(b)).mean() for a, b in zip(narrow.depths, narrow.masked)) > 0.03
