"""Uncertainty-led poking (issue 15, `policy.kind: uncertainty`): pixels of the pick bin drawn in proportion to
(1 - mix) * uniform + mix * (the model's variance + a floor); with mix 0 or no prediction the paper's random
policy itself. On the instant test-double cell's frames (a real camera model, upright boxes in the bins)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.stats import binomtest, chi2_contingency

from cell.config import ConfigError, parse_config
from cell.depth_model import Prediction
from cell.hardware import Hardware
from cell.loop import PickLoop
from cell.policy import RandomPolicy, UncertaintyPolicy, make_policy
from cell.safety import SafetyLimits
from conftest import instant_dict
from kinematics import build_robot
from sim_drivers.build import build_instant_cell
from store import Store

FLOOR = 0.005 ** 2


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """(config, a frame of the seeded pile, the pick bin's box, T_base_cam)."""
    cfg = parse_config(instant_dict(tmp_path_factory.mktemp("data")), "instant")
    cam, _, _, _ = build_instant_cell(cfg, build_robot(cfg.robot), seed=3, n_items=6)
    return cfg, cam.read(), SafetyLimits(cfg).bins["A"], cfg.camera.T_base_cam.matrix()


def bin_pixels(frame, box, T, margin):
    """(H, W) mask of the pixels whose sensor-depth deprojection lies in the bin, `margin` clear of its walls."""
    from cell.policy import deproject_pixels
    h, w = frame.depth.shape
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
    pts, _ = deproject_pixels(uv, frame.depth.ravel(), frame.intrinsics, T, float(box.lo[2]))
    return box.inside_xy(pts, margin).reshape(h, w)


def prediction(frame, var):
    return Prediction(frame.depth.copy(), np.asarray(var, np.float32), "test")


def draws(policy, frame, box, T, pred, n):
    return [policy.choose(frame, box, T, pred) for _ in range(n)]


def test_without_a_prediction_or_at_mix_zero_it_is_the_random_policy(scene):
    cfg, frame, box, T = scene
    m = cfg.policy.wall_margin
    noisy = prediction(frame, np.random.default_rng(0).uniform(0, 1e-3, frame.depth.shape))
    for mix, pred in ((0.7, None), (1.0, None), (0.0, noisy)):
        ours, paper = UncertaintyPolicy(m, mix, FLOOR, seed=11), RandomPolicy(m, seed=11)
        for _ in range(20):
            a, b = ours.choose(frame, box, T, pred), paper.choose(frame, box, T)
            assert a.pixel == b.pixel and np.array_equal(a.target, b.target)
            assert a.policy == "random"  # the record says the paper's policy chose it


def test_uniform_variance_samples_the_bin_as_the_random_policy_does(scene):
    """mix 1 over a constant variance map is uniform over the bin: the same spread over a 3x3 grid of the bin
    as the random policy's (chi-square on the two samples' counts)."""
    cfg, frame, box, T = scene
    m, n = cfg.policy.wall_margin, 600
    flat = prediction(frame, np.full(frame.depth.shape, 1e-4))
    ours = [g.target for g in draws(UncertaintyPolicy(m, 1.0, FLOOR, seed=5), frame, box, T, flat, n)]
    paper = [g.target for g in draws(RandomPolicy(m, seed=5), frame, box, T, None, n)]

    def cells(targets):
        q = (box.local_xy(np.array(targets)) + box.half_xy - m) / (2 * (box.half_xy - m))  # 0..1 across the usable bin
        k = np.clip((q * 3).astype(int), 0, 2)
        return np.bincount(k[:, 0] * 3 + k[:, 1], minlength=9)

    a, b = cells(ours), cells(paper)
    assert a.min() > 20  # every part of the bin is sampled
    assert chi2_contingency(np.stack([a, b]))[1] > 1e-3


def test_high_variance_region_is_poked_as_often_as_the_mix_says(scene):
    cfg, frame, box, T = scene
    m, n = cfg.policy.wall_margin, 400
    inside = bin_pixels(frame, box, T, m)
    cols = np.nonzero(inside)[1]
    patch = inside & (np.arange(inside.shape[1]) < np.quantile(cols, 0.25))[None, :]  # the bin's left quarter
    share = patch.sum() / inside.sum()
    assert 0.05 < share < 0.5
    var = np.where(patch, 1e-3, 0.0)
    for mix in (1.0, 0.7):
        hits = sum(patch[round(g.pixel[1]), round(g.pixel[0])]
                   for g in draws(UncertaintyPolicy(m, mix, FLOOR, seed=2), frame, box, T, prediction(frame, var), n))
        w_patch, w_rest = patch.sum() * (1e-3 + FLOOR), (inside.sum() - patch.sum()) * FLOOR
        expected = (1 - mix) * share + mix * w_patch / (w_patch + w_rest)
        assert binomtest(hits, n, share, alternative="greater").pvalue < 1e-9  # far more often than uniform
        assert binomtest(hits, n, expected).pvalue > 1e-3  # ...and as often as the formula says


def test_never_outside_the_bin_or_within_the_wall_margin(scene):
    """Variance piled onto the walls and outside the bin still only yields pixels clear of the walls."""
    cfg, frame, box, T = scene
    m = cfg.policy.wall_margin
    clear, whole = bin_pixels(frame, box, T, m), bin_pixels(frame, box, T, 0.0)
    var = np.where(clear, 0.0, 1.0)  # the model is unsure only where the policy must not go...
    var[whole & ~clear] = 10.0  # ...most of all in the band along the walls
    grasps = draws(UncertaintyPolicy(m, 1.0, FLOOR, seed=9), frame, box, T, prediction(frame, var), 300)
    targets = np.array([g.target for g in grasps])
    assert box.inside_xy(targets, m).all()
    assert all(clear[int(g.pixel[1]), int(g.pixel[0])] and g.policy == "uncertainty" for g in grasps)
    # ...while it still uses all of the bin it may poke, up to the margin on every side.
    q = box.local_xy(targets)
    assert (q.max(axis=0) > box.half_xy - m - 0.01).all() and (q.min(axis=0) < -(box.half_xy - m - 0.01)).all()


def test_non_finite_variance_counts_as_the_most_uncertain(scene):
    cfg, frame, box, T = scene
    inside = bin_pixels(frame, box, T, cfg.policy.wall_margin)
    r, c = np.argwhere(inside)[len(np.argwhere(inside)) // 2]
    var = np.zeros(frame.depth.shape)
    var[r, c] = np.nan
    var[np.argwhere(inside)[0][0], np.argwhere(inside)[0][1]] = 1.0  # the most unsure finite pixel
    grasps = draws(UncertaintyPolicy(cfg.policy.wall_margin, 1.0, FLOOR, seed=1), frame, box, T, prediction(frame, var), 50)
    hits = sum(g.pixel == (float(c), float(r)) for g in grasps)
    assert 15 <= hits <= 35  # about half: as likely as the unsure pixel, never skipped, never everything


class VarianceModel:
    """A stand-in model: the sensor's depth, and a variance map that is high in the left half of the image
    (about half of the pick bin)."""

    def __init__(self):
        self.calls = 0

    def predict(self, rgb, depth):
        self.calls += 1
        var = np.zeros(depth.shape, np.float32)
        var[:, : depth.shape[1] // 2] = 1e-3
        return depth.copy(), var


def test_the_loop_records_the_policy_it_fed_the_prediction(tmp_path):
    d = copy.deepcopy(instant_dict(tmp_path / "data"))
    d["policy"].update(kind="uncertainty", uncertainty_mix=1.0)
    cfg = parse_config(d, "instant")
    robot = build_robot(cfg.robot)
    cam, arm, grip, reset = build_instant_cell(cfg, robot, seed=3, n_items=6)
    store = Store.open(tmp_path / "store", cell_id="t")
    loop = PickLoop(cfg, Hardware(cam, arm, grip, reset), store, sleep=lambda s: None, robot=robot)
    model = VarianceModel()
    try:
        loop.park()
        loop.attempt()  # before a model is promoted
        loop.use_model(model, "v1")
        for _ in range(5):
            loop.attempt()
        loop.writer.flush()
        first, *guided = list(store.records())
    finally:
        loop.close()
        store.close()
    assert first.extra["policy"] == "random"  # no model yet: the random policy, and the record says so
    # One prediction per frame (a missed poke's frame serves the next pokes: cell/frame_reuse.py).
    assert len(guided) >= 4 and model.calls >= len({r.extra["frame_number"] for r in guided})
    assert all(r.extra["policy"] == "uncertainty" for r in guided)
    # With mix 1 the commanded pixels lie in the unsure half (~40x the odds of a pixel elsewhere).
    assert sum(r.cmd_u < cfg.camera.width / 2 for r in guided) >= len(guided) - 1


def test_config_fields_are_validated(tmp_path):
    d = instant_dict(tmp_path / "data")
    policy = make_policy(parse_config({**d, "policy": {**d["policy"], "kind": "uncertainty", "uncertainty_mix": 0.25,
                                                       "variance_floor": 1e-4}}, "ok").policy)
    assert isinstance(policy, UncertaintyPolicy) and (policy.mix, policy.floor) == (0.25, 1e-4)
    assert parse_config(d, "defaults").policy.uncertainty_mix == 0.7
    for key, bad in (("uncertainty_mix", 1.5), ("uncertainty_mix", -0.1), ("variance_floor", 0.0), ("kind", "curious")):
        with pytest.raises(ConfigError, match=f"policy.{key}"):
            parse_config({**d, "policy": {**d["policy"], key: bad}}, "bad")
