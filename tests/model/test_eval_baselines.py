"""Sensor baselines, metrics and the results schema on small hand-made inputs."""

import json

import numpy as np
import pytest

from cell.evaluation.report import combine_seeds, table_markdown, validate_results, write_report
from model.baselines import (
    GF_SIGMAS_PX,
    Split,
    at_points,
    cup_footprint_depths,
    cup_radius_px,
    fit_bias,
    gaussian_at_points,
    gaussian_filter_depth,
    image_medians,
    sensor_baselines,
    split_from_records,
)
from model.data import read_records
from model.metrics import discard_curve, point_metrics
from model.synthetic import write_synthetic_store
from store import Store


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


def test_fit_bias_is_the_offset_over_the_finite_depths():
    assert fit_bias(np.array([1.0, 2.0, np.nan]), np.array([1.5, 2.5, 7.0])) == pytest.approx(0.5)


def test_the_gaussian_depth_filter_is_a_hole_aware_average():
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


def test_filter_read_at_points_is_the_full_image_filter_there():
    rng = np.random.default_rng(1)
    depths = []
    for _ in range(6):
        d = rng.uniform(0.5, 1.0, (30, 40)).astype(np.float32)
        d[rng.random(d.shape) < 0.3] = np.nan
        depths.append(d)
    g = np.array([[0.0, 0.0], [39.0, 29.0], [20.4, 10.6], [3.0, 25.0], [38.6, 0.2], [10.0, 10.0]])  # corners too
    sigmas = (0.5, 2.0, 8.0, 64.0)
    at = gaussian_at_points(depths, g, sigmas)
    for j, s in enumerate(sigmas):
        assert np.allclose(at[j], at_points([gaussian_filter_depth(d, s) for d in depths], g), atol=1e-5)
    hole = np.full((9, 9), np.nan, np.float32)
    hole[0, 0] = 1.5  # no valid pixel within a 0.5 px filter's reach of the centre: the raw reading stands in
    assert gaussian_at_points([hole], np.array([[4.0, 4.0]]), (0.5,))[0, 0] == pytest.approx(1.5)
    assert GF_SIGMAS_PX[0] == 0.5 and GF_SIGMAS_PX[-1] == pytest.approx(128.0)


def test_cup_footprint_minimum_counts_only_the_pixels_inside_the_disc():
    fx, z = 600.0, 0.8
    r = cup_radius_px(fx, z, 0.034)
    assert r == pytest.approx(600 * 0.017 / 0.8)  # 12.75 px
    u, v = 60.0, 50.0
    inside = np.full((100, 120), z, np.float32)
    inside[54, 59] = 0.76  # offset (-1, 4): 4.12 px
    inside[50 + 9, 60 + 9] = 0.74  # a raised edge on the diagonal at 12.73 px < 12.75: inside
    outside = np.full((100, 120), z, np.float32)
    outside[50 + 10, 60 + 9] = 0.70  # 13.45 px: in the disc's bounding square but outside the disc
    outside[50, 60 + 13] = 0.70  # 13 px along the row: outside
    outside[50, 60 - 12] = np.nan  # holes do not count
    q = (0.0, 0.5)
    cup = cup_footprint_depths([inside, outside], np.array([[u, v], [u, v]]), np.array([fx, fx]), 0.034, q)
    assert cup[0, 0] == pytest.approx(0.74) and cup[1, 0] == pytest.approx(z)  # min: the edge; median: the surface
    assert cup[0, 1] == pytest.approx(z) and cup[1, 1] == pytest.approx(z)
    # The disc scales with the sensed depth: seen from twice as far, the same edge pixel is outside.
    far = inside.copy()
    far[far == np.float32(z)] = 2 * z
    assert cup_footprint_depths([far], np.array([[u, v]]), np.array([fx]), 0.034, q)[0, 0] == pytest.approx(0.76)
    none = np.full((20, 20), np.nan, np.float32)
    assert np.isnan(cup_footprint_depths([none], np.array([[10.0, 10.0]]), np.array([fx]))).all()


def _plateaus(n, seed, noise=0.004, size=48, fx=None):
    """A round item top (the label) around g on a bin floor at an unrelated depth: a filter has an
    optimum width, neither the narrowest (noise) nor the widest (the floor)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    depths, g, z = [], [], []
    for _ in range(n):
        top, (u, v) = rng.uniform(0.6, 0.8), rng.uniform(16, 32, 2)
        d = np.full((size, size), rng.uniform(0.85, 0.95))
        d[(xx - u) ** 2 + (yy - v) ** 2 <= 16] = top
        depths.append((d + rng.normal(0, noise, d.shape)).astype(np.float32))
        g.append((u, v))
        z.append(top)
    return Split(depths, np.array(g), np.array(z), fx=None if fx is None else np.full(n, fx), episodes=np.arange(n) // 5)


def _flat(n, seed, noise=0.004, size=48):
    """A flat surface, biased and with white noise: the wider the filter, the better, without end."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.6, 0.8, n)
    depths = [(t + 0.01 + rng.normal(0, noise, (size, size))).astype(np.float32) for t in z]
    return Split(depths, rng.uniform(10, 38, (n, 2)), z)


def test_filter_grid_flags_only_an_optimum_at_its_edge():
    short = (0.5, 1.0, 2.0, 4.0)
    edge = sensor_baselines(_flat(30, 0), _flat(30, 1), sigmas=short)["sls_gf_bc"]
    assert edge["sigma_px"] == 4.0 and edge["at_grid_edge"] is True and edge["sigma_grid_px"] == [0.5, 4.0]
    rows = sensor_baselines(_plateaus(30, 0), _plateaus(30, 1))
    for key in ("sls_gf", "sls_gf_bc", "sls_gf_bc_median"):
        assert 0.5 < rows[key]["sigma_px"] < 128 and rows[key]["at_grid_edge"] is False
        assert rows[key]["rmse_mm"] < 0.5 * rows["sls_raw"]["rmse_mm"]  # the tuned filter averages the noise away


def test_every_parameter_is_fitted_on_train_only():
    train, test = _plateaus(30, 2, fx=60.0), _plateaus(20, 3, fx=60.0)
    train.z[:5] += 0.08  # a few pokes far off: mean and median biases differ
    a = sensor_baselines(train, test, with_pred=True)
    moved = Split(test.depths, test.g, test.z + np.random.default_rng(4).normal(0.03, 0.02, len(test.z)), test.fx, test.episodes)
    b = sensor_baselines(train, moved, with_pred=True)
    metric_keys = {"rmse_mm", "mae_mm", "bias_mm", "n", "pred"}
    assert {"const_mean", "sls_bc_median", "sls_gf_bc_median", "sls_cup_min", "sls_cup_median_bc"} <= set(a)
    for key in a:
        assert {k: v for k, v in a[key].items() if k not in metric_keys} == {k: v for k, v in b[key].items() if k not in metric_keys}
        assert np.array_equal(a[key]["pred"], b[key]["pred"], equal_nan=True)  # predictions ignore test labels
        assert a[key]["rmse_mm"] != b[key]["rmse_mm"]  # while the metrics read them
    assert a["const_mean"]["value_mm"] == pytest.approx(np.mean(train.z) * 1000)
    assert np.allclose(a["const_mean"]["pred"], np.mean(train.z))
    raw_tr = at_points(train.depths, train.g)
    assert a["sls_bc_median"]["bias_correction_mm"] == pytest.approx(np.median(train.z - raw_tr) * 1000)
    assert a["sls_bc"]["bias_correction_mm"] == pytest.approx(np.mean(train.z - raw_tr) * 1000)
    assert a["sls_bc"]["bias_correction_mm"] > a["sls_bc_median"]["bias_correction_mm"] + 5  # the outliers pull the mean
    assert np.allclose(a["sls_image_median"]["pred"], image_medians(test.depths))
    assert "pred" not in sensor_baselines(train, test)["sls_raw"]  # rows for results.json stay plain numbers
    assert not any(k.startswith("sls_cup") for k in sensor_baselines(Split(train.depths, train.g, train.z), test))


def test_cup_minimum_finds_the_rim_contact_the_raw_reading_misses():
    """A tall item beside g, inside the cup's disc: the rim lands on it, above the floor the raw sensor sees."""
    def make(n, seed):
        rng = np.random.default_rng(seed)
        depths, g, z = [], [], []
        for _ in range(n):
            floor, top = rng.uniform(0.85, 0.95), rng.uniform(0.6, 0.75)
            d = np.full((64, 64), floor) + rng.normal(0, 0.001, (64, 64))
            d[:, 40:] = top + rng.normal(0, 0.001, (64, 24))  # the item's edge 6-9 px from g; the cup's radius is ~10 px
            u = rng.uniform(31, 34)
            depths.append(d.astype(np.float32))
            g.append((u, 32.0))
            z.append(top)
        return Split(depths, np.array(g), np.array(z), fx=np.full(n, 500.0))
    rows = sensor_baselines(make(20, 5), make(20, 6), sigmas=(1.0, 4.0))
    assert rows["sls_raw"]["rmse_mm"] > 100
    assert rows["sls_cup_min_bc"]["rmse_mm"] < 5 and rows["sls_cup_min"]["rmse_mm"] < 10
    assert rows["sls_cup_median"]["rmse_mm"] > 50  # most of the disc is floor: the median misses the rim


def test_split_from_records_spans_several_stores(tmp_path):
    for name, width in (("a", 32), ("b", 40)):
        with Store.open(tmp_path / name, cell_id=name) as s:
            write_synthetic_store(s, 6, width=width, height=24, pokes_per_episode=3)
    records = read_records(tmp_path / "a") + read_records(tmp_path / "b")
    split = split_from_records(records)
    assert len(split.depths) == len(records) == len(split.fx) == len(split.episodes)
    assert np.allclose(split.fx, [1.05 * (32 if r["root"].endswith("a") else 40) for r in records])
    assert split.depths[0].shape == (24, 32) and split.depths[-1].shape == (24, 40)
    assert len(set(split.episodes)) == len({(r["root"], r["episode"]) for r in records}) == 4
    assert np.allclose(split.z, [r["z_cam"] for r in records])


def _row(r, n=10, std=0.0):
    return {"rmse_mm": r, "rmse_std_mm": std, "mae_mm": r / 2, "n": n}


def test_the_report_holds_the_exact_results_with_their_table(tmp_path):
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


@pytest.mark.parametrize("bad, msg", [({"datasets": {"c": {"sls_foo": _row(1.0)}}}, "sls_foo: unknown method"),
                                      ({"datasets": {"c": {"sls_raw": {"rmse_mm": 1.0, "mae_mm": 1.0, "n": 1}}}}, "rmse_std_mm: missing"),
                                      ({"datasets": {"c": {"sls_raw": _row(float("nan"))}}}, "rmse_mm: must be a finite"),
                                      ({"datasets": {"c": {"sls_raw": _row(1.0, n=-1)}}}, "n: must be a count"),
                                      ({}, "top level")])
def test_the_results_schema_names_what_is_wrong(bad, msg):
    with pytest.raises(ValueError, match=msg):
        validate_results(bad)
