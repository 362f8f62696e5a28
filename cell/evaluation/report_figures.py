"""The report's figures (PNG): signed error histograms, studentised residuals, discard curves with bootstrap
bands, Q-Q plots with a normal envelope, a learning curve, a qualitative panel; and `cell predict`'s
pictures of one prediction (`prediction_images`). Every function takes display names ready to print."""

from __future__ import annotations

from pathlib import Path
from statistics import NormalDist

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FixedLocator, NullLocator  # noqa: E402


def _save(fig, path: Path, dpi: int = 110) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def signed_error_histograms(errors: dict[str, np.ndarray], path: Path, title: str) -> Path:
    """Histograms of the signed error (prediction - label, mm) per method on a shared linear axis, so that a bias
    (the cup's compression, a surface the rim lands above) shows as a shifted peak; the central 98 % of all
    errors is drawn, the rest counted in the legend. A log count axis keeps the tails visible."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    finite = [e[np.isfinite(e)] for e in errors.values()]
    allv = np.concatenate(finite + [np.array([-1.0, 1.0])])
    lo, hi = np.percentile(allv, [1, 99])
    lim = max(abs(lo), abs(hi), 1.0)
    bins = np.linspace(-lim, lim, 61)
    for name, f in zip(errors, finite, strict=True):
        out = int(np.sum(np.abs(f) > lim))
        ax.hist(np.clip(f, -lim, lim), bins=bins, histtype="step", lw=1.6,
                label=f"{name}: mean {np.mean(f):+.1f}, median {np.median(f):+.1f} mm" + (f" ({out} beyond)" if out else ""))
    ax.axvline(0, color="k", lw=0.8)
    ax.set(yscale="log", xlabel="prediction - label (mm)", ylabel="test pokes", title=title)
    ax.legend(fontsize=7)
    return _save(fig, path)


def studentised_figure(residuals: dict[str, np.ndarray], path: Path, title: str) -> Path:
    """Signed studentised residuals (error / predicted std) per model against the standard normal density:
    wider than N(0, 1) means overconfident, narrower underconfident, shifted biased."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    bins = np.linspace(-6, 6, 61)
    for name, r in residuals.items():
        r = r[np.isfinite(r)]
        if not r.size:
            continue
        ax.hist(np.clip(r, -6, 6), bins=bins, density=True, histtype="step", lw=1.6,
                label=f"{name}: std {np.std(r):.2f}, |r| > 3: {np.mean(np.abs(r) > 3):.1%}")
    x = np.linspace(-6, 6, 200)
    ax.plot(x, np.exp(-x**2 / 2) / np.sqrt(2 * np.pi), "k--", lw=1, label="N(0, 1)")
    ax.set(yscale="log", ylim=(1e-4, 1), xlabel="(Z_hat - z) / sqrt(V_hat)", ylabel="density", title=title)
    ax.legend(fontsize=7)
    return _save(fig, path)


def discard_band_figure(bands: dict[str, dict], path: Path, title: str) -> Path:
    """RMSE as the most uncertain test pokes are removed, per method: the first seed's curve with its 95 %
    bootstrap band, the other seeds' curves thin. `bands`: method -> {"fractions", "per_seed": [{"rmse": [[v, lo, hi], ...]}]}."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for i, (name, band) in enumerate(bands.items()):
        x = np.asarray(band["fractions"], float) * 100
        colour = f"C{i % 10}"
        for s, seed in enumerate(band["per_seed"]):
            a = np.array([[np.nan if v is None else v for v in r] for r in seed["rmse"]], float)
            if s == 0:
                ax.plot(x, a[:, 0], lw=2, color=colour, label=name)
                ax.fill_between(x, a[:, 1], a[:, 2], color=colour, alpha=0.18)
            else:
                ax.plot(x, a[:, 0], lw=0.8, color=colour, alpha=0.7)
    ax.set(xlabel="most uncertain test pokes removed (%)", ylabel="RMSE (mm)", title=title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def qq_figure(residuals: dict[str, np.ndarray], path: Path, title: str) -> Path:
    """Q-Q plot of studentised residuals (error / predicted std) against a standard normal, with the 95 %
    pointwise envelope of a sample of that size drawn from N(0, 1) (order statistics of uniforms are Beta)."""
    from scipy.stats import beta as beta_dist
    fig, ax = plt.subplots(figsize=(5, 5))
    nd = NormalDist()
    lim, n_max = 3.0, 0
    for name, r in residuals.items():
        r = np.sort(r[np.isfinite(r)])
        if r.size < 2:
            continue
        q = np.array([nd.inv_cdf((i + 0.5) / r.size) for i in range(r.size)])
        ax.plot(q, r, ".", ms=3, label=name)
        lim, n_max = max(lim, float(np.abs(q).max())), max(n_max, r.size)
    if n_max:
        i = np.arange(1, n_max + 1)
        q = np.array([nd.inv_cdf((k - 0.5) / n_max) for k in i])
        env = [np.array([nd.inv_cdf(min(max(p, 1e-12), 1 - 1e-12)) for p in beta_dist.ppf(a, i, n_max - i + 1)]) for a in (0.025, 0.975)]
        ax.fill_between(q, env[0], env[1], color="k", alpha=0.12, label=f"95 % envelope, N(0, 1), n = {n_max}")
    ax.plot([-lim, lim], [-lim, lim], "k--", lw=1)
    ax.set(xlabel="standard normal quantile", ylabel="studentised residual quantile", title=title, ylim=(-3 * lim, 3 * lim))
    ax.legend(fontsize=7)
    return _save(fig, path)


def learning_curve_figure(curve: dict, path: Path, title: str, names: tuple[str, str]) -> Path:
    """Test RMSE with 95 % intervals of DbP and of the sensor baseline (`names`) against the number of train
    pokes, and where DbP's interval first lies wholly below the baseline's."""
    pts = sorted(curve["points"], key=lambda p: p["train_n"])
    x = np.array([p["train_n"] for p in pts], float)
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for key, name, dx in (("dbp", names[0], 0.97), ("baseline", names[1], 1.03)):
        a = np.array([[np.nan if v is None else v for v in p[key]] for p in pts], float)
        ax.errorbar(x * dx, a[:, 0], yerr=[a[:, 0] - a[:, 1], a[:, 2] - a[:, 0]], marker="o", capsize=3, label=name)
    if curve.get("crossing_train_n") is not None:
        ax.axvline(curve["crossing_train_n"], color="k", ls=":", lw=1, label=f"DbP below from {curve['crossing_train_n']} pokes")
    ax.set(xscale="log", xlabel="train pokes", ylabel="test RMSE (mm)", title=title)
    ax.xaxis.set_major_locator(FixedLocator(x))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xticklabels([f"{int(v)}" for v in x])
    ax.legend(fontsize=8)
    return _save(fig, path)


def qualitative_panel(rgb: np.ndarray, depth: np.ndarray, z_hat: np.ndarray, v_hat: np.ndarray, path: Path,
                      title: str = "", g: np.ndarray | None = None) -> Path:
    """RGB, sensor depth, Z_hat, sqrt(V_hat), and Z_hat over RGB, on one shared depth colour scale."""
    fig, axes = plt.subplots(1, 5, figsize=(20, 4))
    finite = np.concatenate([depth[np.isfinite(depth)], z_hat.ravel()])
    lo, hi = np.percentile(finite, [1, 99])
    panels = [(rgb, "RGB", None), (depth, "sensor depth (m; white = hole)", "viridis"),
              (z_hat, "DbP depth Z_hat (m)", "viridis"), (np.sqrt(v_hat) * 1000, "DbP std sqrt(V_hat) (mm)", "magma")]
    for ax, (img, name, cmap) in zip(axes, panels):
        kw = {"vmin": lo, "vmax": hi} if cmap == "viridis" else {}
        im = ax.imshow(img, cmap=cmap, **kw) if cmap else ax.imshow(img)
        if cmap:
            fig.colorbar(im, ax=ax, fraction=0.046)
        ax.set_title(name)
    axes[4].imshow(rgb)
    axes[4].imshow(z_hat, cmap="viridis", vmin=lo, vmax=hi, alpha=0.55)
    axes[4].set_title("overlay")
    if g is not None:
        for ax in axes:
            ax.plot(g[:, 0], g[:, 1], "r+", ms=8)
    for ax in axes:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def prediction_images(out: Path, rgb: np.ndarray, depth: np.ndarray, z: np.ndarray, v: np.ndarray,
                      g: tuple[float, float] | None = None) -> list[Path]:
    """`cell predict`'s pictures of one prediction in `out`: depth.png (Z_hat, turbo), uncertainty.png
    (sqrt(V_hat), magma), overlay.png (depth over RGB) and panel.png (RGB, sensor depth, Z_hat,
    sqrt(V_hat), overlay; `g`, the contact pixel (u, v), marked when given). Returns their paths."""
    from matplotlib import colormaps

    finite = np.concatenate([z[np.isfinite(z)].ravel(), depth[np.isfinite(depth)].ravel()])
    lo, hi = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
    std_mm = np.sqrt(v) * 1000.0

    def colour(a, cmap, vmin, vmax):
        t = np.clip((a - vmin) / max(vmax - vmin, 1e-9), 0, 1)
        img = colormaps[cmap](np.nan_to_num(t))[..., :3]
        img[~np.isfinite(a)] = 0.0
        return (img * 255).astype(np.uint8)

    dep = colour(z, "turbo", lo, hi)
    unc = colour(std_mm, "magma", 0.0, float(np.percentile(std_mm, 99)))
    overlay = (0.5 * rgb + 0.5 * dep).astype(np.uint8)
    paths = [out / "depth.png", out / "uncertainty.png", out / "overlay.png"]
    for p, img in zip(paths, (dep, unc, overlay), strict=True):
        plt.imsave(p, img)
    fig, ax = plt.subplots(1, 5, figsize=(17, 3.6))
    panels = [(rgb, None, "RGB"), (depth, "turbo", "sensor depth (m)"), (z, "turbo", "Z_hat (m)"),
              (std_mm, "magma", "sqrt(V_hat) (mm)"), (overlay, None, "overlay")]
    for a, (img, cmap, title) in zip(ax, panels, strict=True):
        kw = {} if cmap is None else dict(cmap=cmap, vmin=lo if cmap == "turbo" else 0,
                                          vmax=hi if cmap == "turbo" else None)
        im = a.imshow(img, **kw)
        if cmap:
            fig.colorbar(im, ax=a, fraction=0.046)
        a.set_title(title)
        a.axis("off")
        if g is not None:
            a.plot([g[0]], [g[1]], "w+", ms=10, mew=2)
    fig.tight_layout()
    fig.savefig(out / "panel.png", dpi=100)
    plt.close(fig)
    return paths + [out / "panel.png"]
