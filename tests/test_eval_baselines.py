"""Sensor baselines, metrics and the results schema on small hand-made inputs."""

import json

import numpy as np
import pytest

from model.baselines import Split, at_points, fit_bias, gaussian_filter_depth, sensor_baselines
from model.metrics import discard_curve, point_metrics
from model.report import combine_seeds, table_markdown, validate_results, write_report


def test_point_metrics_by_hand():
    m = point_metrics(np.array([1.0, 1.002, 0.996, np.nan]), np.array([1.0, 1.0, 1.0, 1.0]))
    assert m["n"] == 3
    assert m["rmse_mm"] == pytest.approx(np.sqrt((0 + 4 + 16) / 3))
    assert m["mae_mm"] == pytest.approx(2.0) and m["bias_mm"] == pytest.approx(-2 / 3)


def test_discard_curve_drops_the_most_uncertain_first():
    pred, z = np.array([0.0, 0.0, 0.0, 0.010]), np.zeros(4)
    var = np.array([1.0, 1.0, 1.0, 9.0])
    c = discard_curve(pred, z, var, fractions=(0.0, 0.25))
    assert c[0.0] == pytest.approx(5.0) and c[0.25] == pytest.approx(0.0)


def test_bias_correction_and_filter_by_hand():
    assert fit_bias(np.array([1.0, 2.0, np.nan]), np.array([1.5, 2.5, 7.0])) == pytest.approx(0.5)
    d = np.full((9, 9), 2.0, np.float32)
    d[4, 4] = np.nan  # a hole in a flat wall: the filter fills it with the wall's depth
    f = gaussian_filter_depth(d, 1.0)
    assert np.allclose(f, 2.0, atol=1e-6)
    d2 = np.full((9, 9), np.nan, np.float32)
    assert np.isnan(gaussian_filter_depth(d2, 1.0)).all()
    spike = np.full((21, 21), 1.0, np.float32)
    spike[10, 10] = 2.0  # a single noisy pixel is averaged down
    assert gaussian_filter_depth(spike, 2.0)[10, 10] < 1.1


def test_raw_reads_the_nearest_valid_ring_at_holes():
    d = np.full((5, 5), np.nan, np.float32)
    d[2, 4], d[2, 0] = 1.0, 3.0
    assert at_points([d], np.array([[2.0, 2.0]]))[0] == pytest.approx(2.0)  # both at Chebyshev distance 2


def test_sensor_baselines_on_a_biased_noisy_sensor():
    rng = np.random.default_rng(0)

    def make(n):
        depths, g, z = [], [], []
        for _ in range(n):
            truth = rng.uniform(0.7, 0.9)
            d = (truth + 0.02 + rng.normal(0, 0.004, (32, 32))).astype(np.float32)  # +20 mm bias, white noise
            d[rng.random((32, 32)) < 0.1] = np.nan
            depths.append(d)
            g.append(rng.uniform(4, 27, 2))
            z.append(truth)
        return Split(depths, np.array(g), np.array(z))

    res = sensor_baselines(make(40), make(40))
    assert res["sls_raw"]["bias_mm"] == pytest.approx(20, abs=2)
    assert res["sls_bc"]["rmse_mm"] < 6 < res["sls_raw"]["rmse_mm"]  # BC removes the bias
    assert res["sls_gf_bc"]["sigma_px"] >= 2  # once the bias is gone, white noise wants a wide filter
    assert res["sls_gf_bc"]["rmse_mm"] < min(res["sls_bc"]["rmse_mm"], res["sls_gf"]["rmse_mm"])
    assert res["sls_gf_bc"]["rmse_mm"] < 2


def _row(r, n=10, std=0.0):
    return {"rmse_mm": r, "rmse_std_mm": std, "mae_mm": r / 2, "n": n}


def test_results_schema_and_table(tmp_path):
    results = {"datasets": {"consumer": {"sls_raw": _row(20.0), "mdbp_rgbd": {**combine_seeds(
        [point_metrics(np.array([0.01, 0.0]), np.zeros(2)), point_metrics(np.array([0.02, 0.0]), np.zeros(2))])}},
        "adversarial": {"sls_raw": _row(400.0)}}}
    validate_results(results)
    row = results["datasets"]["consumer"]["mdbp_rgbd"]
    assert row["seeds"] == 2 and row["rmse_mm"] == pytest.approx((np.sqrt(50) + np.sqrt(200)) / 2)
    table = table_markdown(results)
    assert "| raw | 20.0 | 10.0 | 400.0 | 200.0 |" in table and "±" in table
    path = write_report(tmp_path, results, {}, ["a note"])
    assert json.loads((tmp_path / "results.json").read_text()) == results
    assert "Table I" in path.read_text()
    for bad, msg in [({"datasets": {"c": {"sls_foo": _row(1.0)}}}, "sls_foo: unknown method"),
                     ({"datasets": {"c": {"sls_raw": {"rmse_mm": 1.0, "mae_mm": 1.0, "n": 1}}}}, "rmse_std_mm: missing"),
                     ({"datasets": {"c": {"sls_raw": _row(float("nan"))}}}, "rmse_mm: must be a finite"),
                     ({"datasets": {"c": {"sls_raw": _row(1.0, n=-1)}}}, "n: must be a count"),
                     ({}, "top level")]:
        with pytest.raises(ValueError, match=msg):
            validate_results(bad)
