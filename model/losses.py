"""The paper's losses over single-pixel labels.

The predictions are read at the grasp pixels only (`gather_at`: bilinear, so a sub-pixel `g` and a
resized image agree). Residuals are taken in units of the network's `depth_scale` so the losses are O(1)
whatever the camera distance: `r = (z_hat - z) / s`, `v_n = v_hat / s^2`.

- `J_Z = l+/N+ * sum(y * r^2) + l-/N- * sum((1 - y) * r^2)`; a batch with no success (or no failure)
  simply drops that term.
- LL-DbP: the Gaussian negative log likelihood `r^2 / (2 v_n) + log(v_n) / 2`, weighted per pick like
  `J_Z`. Plain NLL trained from scratch can run away (the variance grows to explain a bad mean), so two
  remedies are offered: `beta` (beta-NLL, Seitzer et al. 2022: each term times stopgrad(v_n)^beta;
  beta = 0 is plain NLL, 0.5 works well) and a warm-up on `J_Z` alone (`lldbp_loss(..., warmup=True)`).
- M-DbP: `J_Z + l_V * mean((stopgrad(r^2) - v_n)^2)`: the stop-gradient keeps `J_V` out of the depth head.
  `var_target="log_r2"` regresses logs instead, `mean((stopgrad(log(r^2 + eps)) + LOG_CHI2_BIAS - log v_n)^2)`:
  r^2 is heavy-tailed (a few edge misses dominate the squared J_V, so V_hat learns the tails, not the ranking);
  for r ~ N(0, sigma^2), E[log r^2] = log sigma^2 - 1.27, so adding 1.27 puts the fixed point at v_n = sigma^2.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def gather_at(maps: torch.Tensor, g: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample (B,C,H,W) maps at one point per image. `g` is (B,2) in normalised coordinates
    (`x = 2 (u + 0.5) / W - 1`, `y` likewise with `v` and `H`; see `model.data.normalise_pixels`), which
    do not depend on the resolution. Returns (B,C). Bilinear (the default) spreads the gradient over the
    four nearest pixels, so a sub-pixel `g` at a reduced training resolution is used as it is; `nearest`
    reads the one pixel holding `g`."""
    grid = g.to(maps.dtype).view(-1, 1, 1, 2)
    return F.grid_sample(maps, grid, mode=mode, padding_mode="border", align_corners=False)[:, :, 0, 0]


def _pick_weights(y: torch.Tensor, lam_pos: float, lam_neg: float) -> torch.Tensor:
    """Per-pick weights l+/N+ for successes and l-/N- for failures (0 where a class is absent)."""
    y = y.float()
    n_pos, n_neg = y.sum(), (1 - y).sum()
    w_pos = lam_pos / n_pos.clamp(min=1)
    w_neg = lam_neg / n_neg.clamp(min=1)
    return y * w_pos + (1 - y) * w_neg


def jz_loss(z_hat: torch.Tensor, z: torch.Tensor, y: torch.Tensor, scale: float = 1.0,
            lam_pos: float = 1.0, lam_neg: float = 1.0) -> torch.Tensor:
    """`J_Z` over (B,) predictions at the grasp pixels, labels `z` and successes `y`."""
    r2 = ((z_hat - z) / scale) ** 2
    return (_pick_weights(y, lam_pos, lam_neg) * r2).sum()


def nll_terms(z_hat, v_hat, z, scale: float = 1.0, beta: float = 0.0) -> torch.Tensor:
    vn = v_hat / scale**2
    r2 = ((z_hat - z) / scale) ** 2
    nll = 0.5 * r2 / vn + 0.5 * torch.log(vn)
    if beta:
        nll = nll * vn.detach() ** beta
    return nll


def lldbp_loss(z_hat, v_hat, z, y, scale: float = 1.0, lam_pos: float = 1.0, lam_neg: float = 1.0,
               beta: float = 0.0, warmup: bool = False) -> torch.Tensor:
    """LL-DbP. With `warmup`, `J_Z` only (the variance head is left alone until the depth is sensible)."""
    if warmup:
        return jz_loss(z_hat, z, y, scale, lam_pos, lam_neg)
    return (_pick_weights(y, lam_pos, lam_neg) * nll_terms(z_hat, v_hat, z, scale, beta)).sum()


LOG_CHI2_BIAS = 1.2703628454614782  # -E[log chi^2_1] = gamma + log 2
LOG_R2_EPS_M2 = 1e-8  # m^2: (0.1 mm)^2, below any residual that matters; keeps log(r^2) finite at r = 0
VAR_TARGETS = ("r2", "log_r2")


def jv_loss(z_hat, v_hat, z, scale: float = 1.0, target: str = "r2") -> torch.Tensor:
    """`J_V = mean((stopgrad(v) - v_hat)^2)`, `v` the squared residual (`target="r2"`), or the same between
    logs with the chi-square bias corrected (`"log_r2"`, see the module doc): no gradient reaches `z_hat`."""
    v = (((z_hat - z) / scale) ** 2).detach()
    vn = v_hat / scale**2
    if target == "log_r2":
        return ((torch.log(v + LOG_R2_EPS_M2 / scale**2) + LOG_CHI2_BIAS - torch.log(vn)) ** 2).mean()
    if target != "r2":
        raise ValueError(f"var_target: unknown {target!r}; choose one of {', '.join(VAR_TARGETS)}")
    return ((v - vn) ** 2).mean()


def mdbp_loss(z_hat, v_hat, z, y, scale: float = 1.0, lam_pos: float = 1.0, lam_neg: float = 1.0,
              lam_v: float = 1.0, var_target: str = "r2") -> torch.Tensor:
    return jz_loss(z_hat, z, y, scale, lam_pos, lam_neg) + lam_v * jv_loss(z_hat, v_hat, z, scale, var_target)


def dbp_loss(kind: str, z_hat, v_hat, z, y, scale: float, lam_pos: float = 1.0, lam_neg: float = 1.0,
             lam_v: float = 1.0, beta: float = 0.0, warmup: bool = False, var_target: str = "r2") -> torch.Tensor:
    """Dispatch on the configured loss name (`mdbp` or `lldbp`); `var_target` is M-DbP's."""
    if kind == "mdbp":
        return mdbp_loss(z_hat, v_hat, z, y, scale, lam_pos, lam_neg, lam_v, var_target)
    if kind == "lldbp":
        return lldbp_loss(z_hat, v_hat, z, y, scale, lam_pos, lam_neg, beta, warmup)
    raise ValueError(f"loss: unknown {kind!r}; choose mdbp or lldbp")
