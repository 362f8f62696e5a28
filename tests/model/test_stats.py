"""Cluster bootstrap intervals (model.stats) on synthetic errors with a known RMSE."""

import numpy as np
import pytest
import scipy.stats

from model import stats
from model.metrics import discard_curve
from model.stats import Interval, bootstrap_rmse, discard_band, learning_curve_crossing, paired_ratio

E, M = 20, 15  # test episodes, pokes per episode
EPISODES = np.repeat(np.arange(E), M)


def clustered(rng, between=1.0, within=1.0):
    """Errors with an episode effect (a hard bin fill) plus poke noise: population RMSE sqrt(b^2 + w^2)."""
    return rng.normal(0, between, E)[EPISODES] + rng.normal(0, within, E * M)


def _rms(x, axis=-1):
    return np.sqrt(np.mean(x**2, axis=axis))


def test_cluster_interval_covers_the_truth_where_an_iid_interval_is_too_narrow():
    rng = np.random.default_rng(123)
    truth = np.sqrt(2.0)
    hits, hits_iid, widths, widths_iid = 0, 0, [], []
    for rep in range(200):
        err = clustered(rng)
        iv = bootstrap_rmse(err, EPISODES, n=1000, seed=rep)
        iid = scipy.stats.bootstrap((err,), _rms, n_resamples=1000, method="percentile",
                                    rng=np.random.default_rng(rep)).confidence_interval  # pokes as independent
        hits += iv.lo <= truth <= iv.hi
        hits_iid += iid.low <= truth <= iid.high
        widths.append(iv.hi - iv.lo)
        widths_iid.append(iid.high - iid.low)
    assert 0.90 <= hits / 200 <= 0.99
    assert hits_iid / 200 < 0.80  # ignoring that an episode's pokes share its fill: far below 95 %
    assert np.mean(widths_iid) < 0.7 * np.mean(widths)


def test_one_poke_per_episode_is_the_ordinary_bootstrap():
    err = np.random.default_rng(4).normal(0, 2.0, 400)
    iv = bootstrap_rmse(err, np.arange(400), n=4000, seed=1)
    ref = scipy.stats.bootstrap((err,), _rms, n_resamples=4000, method="percentile",
                                rng=np.random.default_rng(2)).confidence_interval
    assert iv.value == pytest.approx(_rms(err))
    assert iv.lo == pytest.approx(ref.low, rel=0.02) and iv.hi == pytest.approx(ref.high, rel=0.02)


def test_the_bootstrap_leaves_non_finite_errors_out_whatever_the_labels():
    err = np.array([1.0, 2.0, np.nan, 3.0, np.inf, 1.0])
    eps = np.array(["a", "a", "b", "c", "c", "d"])
    iv = bootstrap_rmse(err, eps, n=200)
    assert iv.value == pytest.approx(np.sqrt((1 + 4 + 9 + 1) / 4))
    finite = np.isfinite(err)  # the same interval as on the finite pokes alone (same seed, same resamples)
    assert iv == bootstrap_rmse(err[finite], eps[finite], n=200)
    assert iv.lo < iv.value < iv.hi
    assert np.isnan(bootstrap_rmse([1.0], [0]).lo)
    with pytest.raises(ValueError, match="episode labels"):
        bootstrap_rmse(err, eps[:3])


def test_paired_ratio_sees_a_small_consistent_gain_that_separate_intervals_miss():
    rng = np.random.default_rng(7)
    shared = clustered(rng, 3.0, 3.0)  # what is hard for one is hard for the other
    a, b = shared + rng.normal(0, 0.3, E * M), 1.12 * shared + rng.normal(0, 0.3, E * M)
    r = paired_ratio(a, b, EPISODES, n=2000)
    assert r.value == pytest.approx(_rms(a) / _rms(b))
    assert r.hi < 1.0 and r.lo > 0.8
    ia, ib = bootstrap_rmse(a, EPISODES), bootstrap_rmse(b, EPISODES)
    assert ia.hi > ib.lo  # the two RMSE intervals overlap: only the paired interval resolves the gain


def test_the_paired_ratio_interval_tells_a_clear_win_from_a_tie():
    rng = np.random.default_rng(8)
    better = paired_ratio(clustered(rng, 0.5, 0.5), clustered(rng), EPISODES, n=1000)
    assert better.hi < 1.0
    covered = 0
    for rep in range(100):
        shared = clustered(rng)
        a, b = shared + clustered(rng, 0.3, 0.6), shared + clustered(rng, 0.3, 0.6)  # the same distribution
        r = paired_ratio(a, b, EPISODES, n=1000, seed=rep)
        covered += r.lo <= 1.0 <= r.hi
    assert covered >= 88
    # Points where either has no prediction are left out of both.
    a, b = np.array([1.0, np.nan, 2.0, 2.0]), np.array([2.0, 5.0, np.nan, 4.0])
    assert paired_ratio(a, b, [0, 0, 1, 1], n=100).value == pytest.approx(0.5)


def test_same_seed_same_interval_other_seed_other_interval():
    rng = np.random.default_rng(9)
    err, other, var = clustered(rng), clustered(rng), rng.random(E * M)
    for f in (lambda s: bootstrap_rmse(err, EPISODES, n=500, seed=s),
              lambda s: paired_ratio(err, other, EPISODES, n=500, seed=s),
              lambda s: tuple(discard_band(err, var, EPISODES, (0.2,), n=500, seed=s)["rmse"].values())):
        assert f(3) == f(3)
        assert f(3) != f(4)


def test_the_discard_band_is_the_discard_curve_bootstrapped_within_each_resample():
    rng = np.random.default_rng(10)
    err = clustered(rng)
    var = np.abs(err) + rng.normal(0, 0.5, E * M)  # an informative uncertainty
    fractions = (0.0, 0.1, 0.2, 0.5)
    band = discard_band(err, var, EPISODES, fractions, n=300, seed=5)
    curve = discard_curve(err / 1000, np.zeros_like(err), var, fractions)  # metres in, mm out
    for f in fractions:
        assert band["rmse"][f].value == pytest.approx(curve[f])
    # Brute force: the same resamples, each discarded by discard_curve itself.
    clusters = stats._Clusters(EPISODES)
    reps = {f: [] for f in fractions}
    for idx, offsets in clusters.resamples(300, np.random.default_rng(5), budget=stats._DISCARD_BUDGET):
        for start, stop in zip(offsets[:-1], offsets[1:]):
            pick = idx[start:stop]
            c = discard_curve(err[pick] / 1000, np.zeros(len(pick)), var[pick], fractions)
            for f in fractions:
                reps[f].append(c[f])
    for f in fractions:
        lo, hi = np.quantile(reps[f], [0.025, 0.975])
        assert band["rmse"][f].lo == pytest.approx(lo) and band["rmse"][f].hi == pytest.approx(hi)


def test_discard_reduction_interval_excludes_zero_only_for_an_informative_variance():
    rng = np.random.default_rng(11)
    err = clustered(rng)
    informative = discard_band(err, np.abs(err) + rng.normal(0, 0.3, E * M), EPISODES, (0.2,), n=1000)
    useless = discard_band(err, rng.random(E * M), EPISODES, (0.2,), n=1000)
    assert informative["reduction"][0.2].lo > 0.15
    assert useless["reduction"][0.2].lo < 0.0 < useless["reduction"][0.2].hi
    assert informative["reduction"][0.2].value == pytest.approx(1 - informative["rmse"][0.2].value / _rms(err))


def test_learning_curve_crossing_is_the_first_size_with_separated_intervals():
    dbp = {125: (30, 25, 36), 250: (24, 21, 27), 500: (20, 18, 22), 1000: (17, 15, 19)}
    sensor = {125: (25, 22, 28), 250: (25, 22, 28), 500: (25, 23, 27), 1000: (25, 23, 27), 2000: (25, 23, 27)}
    assert learning_curve_crossing(dbp, sensor) == 500  # at 250 the intervals still overlap (27 > 22)
    assert learning_curve_crossing({125: Interval(30, 25, 36)}, sensor) is None
    assert learning_curve_crossing(dbp, {4000: (25, 23, 27)}) is None  # no size in common
