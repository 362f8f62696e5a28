"""The paper's losses against hand-computed values, and the stop-gradient of M-DbP."""

import math

import numpy as np
import pytest
import torch

from model.losses import LOG_CHI2_BIAS, dbp_loss, gather_at, jv_loss, jz_loss, lldbp_loss, mdbp_loss
from model.network import build_network

T = torch.tensor


def test_jz_weights_each_outcome_by_its_own_count():
    z_hat, z, y = T([1.0, 2.0, 3.0, 4.0]), T([1.0, 1.0, 1.0, 1.0]), T([1.0, 1.0, 0.0, 0.0])
    # squared errors 0, 1 | 4, 9: 2/2 * (0 + 1) + 0.5/2 * (4 + 9) = 4.25
    assert jz_loss(z_hat, z, y, lam_pos=2.0, lam_neg=0.5).item() == pytest.approx(4.25)
    # in units of scale 2: errors^2 / 4
    assert jz_loss(z_hat, z, y, scale=2.0, lam_pos=2.0, lam_neg=0.5).item() == pytest.approx(0.25 + 0.25 * 3.25)


def test_jz_with_one_class_absent_drops_that_term():
    z_hat, z = T([3.0, 5.0]), T([1.0, 1.0])
    assert jz_loss(z_hat, z, T([1.0, 1.0]), lam_pos=1.0, lam_neg=7.0).item() == pytest.approx((4 + 16) / 2)
    assert jz_loss(z_hat, z, T([0.0, 0.0]), lam_pos=7.0, lam_neg=1.0).item() == pytest.approx((4 + 16) / 2)


def test_lldbp_is_the_gaussian_nll():
    z_hat, v_hat, z, y = T([1.0]), T([4.0]), T([3.0]), T([1.0])
    nll = 4 / (2 * 4) + 0.5 * math.log(4)
    assert lldbp_loss(z_hat, v_hat, z, y).item() == pytest.approx(nll)
    # scale 2: residual 1, variance 1 -> 0.5 + 0
    assert lldbp_loss(z_hat, v_hat, z, y, scale=2.0).item() == pytest.approx(0.5)
    assert lldbp_loss(z_hat, v_hat, z, y, warmup=True).item() == pytest.approx(4.0)  # J_Z alone


def test_lldbp_beta_rescales_the_nll():
    z_hat, v_hat, z, y = T([1.0]), T([4.0]), T([3.0]), T([1.0])
    nll = 4 / (2 * 4) + 0.5 * math.log(4)
    assert lldbp_loss(z_hat, v_hat, z, y, beta=0.5).item() == pytest.approx(nll * 2.0)


def test_beta_nll_weights_the_gradient_not_only_the_value():
    z_hat = T([1.0], requires_grad=True)
    lldbp_loss(z_hat, T([4.0]), T([3.0]), T([1.0]), beta=1.0).backward()
    # d/dz_hat of (z_hat - z)^2 / (2 v) times stopgrad(v) = (z_hat - z) = -2
    assert z_hat.grad.item() == pytest.approx(-2.0)


def test_mdbp_adds_lambda_v_times_jv():
    z_hat, v_hat, z, y = T([1.0, 2.0]), T([1.0, 1.0]), T([0.0, 0.0]), T([1.0, 0.0])
    assert jv_loss(z_hat, v_hat, z).item() == pytest.approx(((1 - 1) ** 2 + (4 - 1) ** 2) / 2)
    assert mdbp_loss(z_hat, v_hat, z, y, lam_v=0.5).item() == pytest.approx(5.0 + 0.5 * 4.5)
    assert dbp_loss("mdbp", z_hat, v_hat, z, y, 1.0, lam_v=0.5).item() == pytest.approx(7.25)
    with pytest.raises(ValueError, match="unknown 'l2'"):
        dbp_loss("l2", z_hat, v_hat, z, y, 1.0)


def test_log_r2_jv_converges_to_the_true_variance_despite_outliers():
    """J_V on log r^2: the value and gradient by hand, the minimiser over Gaussian residuals is sigma^2 (the
    chi-square bias corrected), and one huge residual moves it far less than it moves the r^2 target's."""
    z_hat, z = T([0.3]), T([0.0])
    v_hat = T([0.04], requires_grad=True)
    loss = jv_loss(z_hat, v_hat, z, scale=0.1, target="log_r2")
    d = math.log(9.0 + 1e-6) + LOG_CHI2_BIAS - math.log(4.0)  # r^2 = 9, v_n = 4 (units of 0.1 m)
    assert loss.item() == pytest.approx(d * d, rel=1e-5)
    loss.backward()
    assert v_hat.grad.item() == pytest.approx(-2 * d / 0.04, rel=1e-4)  # d/dv of (c - log v)^2 = -2 (c - log v) / v
    assert LOG_CHI2_BIAS == pytest.approx(0.5772156649 + math.log(2))
    r = torch.randn(200_000, generator=torch.Generator().manual_seed(0)) * 0.02  # sigma 20 mm
    logv = torch.zeros((), requires_grad=True)
    opt = torch.optim.Adam([logv], lr=0.05)
    for _ in range(400):
        opt.zero_grad()
        jv_loss(r, 0.01 * torch.exp(logv).expand(len(r)), torch.zeros_like(r), scale=0.1, target="log_r2").backward()
        opt.step()
    assert 0.01 * math.exp(logv.item()) == pytest.approx(0.02**2, rel=0.02)
    # the r^2 target's minimiser is the mean r^2: one 1 m miss in 1,000 triples it; log r^2 barely moves
    tail = torch.cat([r[:999], T([1.0])])
    for target, most in (("r2", None), ("log_r2", 1.1)):
        grid = torch.logspace(-5, -1, 400)
        costs = [jv_loss(tail, v.expand(len(tail)), torch.zeros_like(tail), scale=0.1, target=target).item() for v in grid]
        best = float(grid[int(np.argmin(costs))]) / float((r[:999] ** 2).mean())
        assert (best > 2.0) if most is None else (best < most), (target, best)
    with pytest.raises(ValueError, match="unknown 'r4'"):
        jv_loss(z_hat, v_hat, z, target="r4")
    assert dbp_loss("mdbp", z_hat, v_hat, z, T([1.0]), 0.1, var_target="log_r2").item() == pytest.approx(9.0 + d * d, rel=1e-5)


def test_jv_sends_no_gradient_into_the_depth_head():
    torch.manual_seed(0)
    net = build_network("small", use_depth=True, depth_ref=0.9)
    rgb = torch.randint(0, 255, (4, 3, 32, 32), dtype=torch.uint8)
    depth = 0.9 + 0.05 * torch.rand(4, 1, 32, 32)
    g, z = torch.rand(4, 2) * 2 - 1, torch.full((4,), 0.85)
    zh, vh = net(rgb, depth)
    jv_loss(gather_at(zh, g)[:, 0], gather_at(vh, g)[:, 0], z, scale=0.1).backward()
    assert net.head_z.weight.grad is None or not net.head_z.weight.grad.any()
    assert net.head_z.bias.grad is None or not net.head_z.bias.grad.any()
    assert net.head_v.weight.grad.abs().sum() > 0
    # and the depth head's gradient under M-DbP is exactly J_Z's
    net.zero_grad()
    zh, vh = net(rgb, depth)
    zg, vg = gather_at(zh, g)[:, 0], gather_at(vh, g)[:, 0]
    mdbp_loss(zg, vg, z, torch.ones(4), scale=0.1, lam_v=3.0).backward()
    g_mdbp = net.head_z.weight.grad.clone()
    net.zero_grad()
    zh, vh = net(rgb, depth)
    jz_loss(gather_at(zh, g)[:, 0], z, torch.ones(4), scale=0.1).backward()
    assert torch.allclose(g_mdbp, net.head_z.weight.grad)


def test_gather_is_bilinear_at_normalised_pixel_coordinates():
    maps = torch.arange(12.0).view(1, 1, 3, 4)  # value = 4 * row + col
    def at(u, v):
        g = T([[2 * (u + 0.5) / 4 - 1, 2 * (v + 0.5) / 3 - 1]])
        return gather_at(maps, g).item()
    assert at(2, 1) == pytest.approx(6.0)  # a pixel centre reads that pixel
    assert at(2.5, 1) == pytest.approx(6.5)  # halfway between two columns
    assert at(1, 0.25) == pytest.approx(1 + 0.25 * 4)
