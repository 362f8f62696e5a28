"""The closed-loop bench's pictures (PNG): the stand-off audit of the guided pokes, and the learning curves of
random against uncertainty-led poking.

The stand-off audit is the overshoot claim as one can see it: for every guided poke, how far the surface the cup
met lay below the stand-off the fast part ended at (the sim's true first touch under the rim where the store has
it, else the label), against the sigma the stand-off was planned with. Every point below zero is a fast part
that ended in free air; a point above it an overshoot.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def standoff_clearances(store_dir: Path) -> dict[str, np.ndarray]:
    """Per guided poke of the store at `store_dir`: `clearance_mm`, the stand-off's height over the surface met
    (positive: the fast part ended above it), `sigma_mm`, and `by_truth` (1 where the sim's true first touch
    was used, 0 where only the label was)."""
    from store import StoreReader
    rows = []
    with StoreReader.open(store_dir) as reader:
        for r in reader.rows(["z", "extra"]):
            e = r["extra"] or {}
            a = e.get("approach") or {}
            if not a.get("guided") or a.get("standoff_z") is None:
                continue
            truth = e.get("contact_z")
            if truth is None and e.get("early_retract"):
                continue  # a sim force fault without its truth: the label is no surface
            met = truth if truth is not None else r["z"]
            rows.append(((a["standoff_z"] - met) * 1000, (a.get("sigma") or np.nan) * 1000, truth is not None))
    arr = np.array(rows, float).reshape(-1, 3)
    return {"clearance_mm": arr[:, 0], "sigma_mm": arr[:, 1], "by_truth": arr[:, 2]}


def standoff_audit_figure(stores: dict[str, Path], path: Path, title: str) -> dict[str, dict]:
    """The audit (module docstring) of each named store, one panel each, saved to `path`. Returns per name the
    guided pokes, the overshoots (clearance under 0) and the smallest clearance (mm)."""
    data = {name: standoff_clearances(p) for name, p in stores.items()}
    fig, axes = plt.subplots(1, len(data), figsize=(6 * len(data), 4.2), squeeze=False)
    out = {}
    for ax, (name, d) in zip(axes[0], data.items(), strict=True):
        c, s = d["clearance_mm"], d["sigma_mm"]
        over = int(np.sum(c < 0))
        out[name] = {"guided": len(c), "overshoots": over, "min_clearance_mm": float(c.min()) if len(c) else None}
        ax.scatter(s, c, s=6, alpha=0.35, color="tab:blue", label=f"guided pokes (n = {len(c)})")
        if over:
            ax.scatter(s[c < 0], c[c < 0], s=14, color="tab:red", label=f"overshoots: {over}")
        ax.axhline(0, color="k", lw=1, label="below 0: the surface lay above the stand-off")
        src = "the sim's true first touch" if len(c) and d["by_truth"].all() else "the surface met"
        ax.set(xlabel="sigma at the pixel (mm)", ylabel=f"stand-off above {src} (mm)", title=name)
        ax.text(0.98, 0.97, f"{over} of {len(c)} overshot" + (f"\nlowest {c.min():+.1f} mm" if len(c) else ""),
                transform=ax.transAxes, ha="right", va="top", fontsize=9)
        if len(c):
            ax.set_ylim(bottom=min(float(c.min()), 0.0) - 10.0)  # the zero line in view, with room under it
            ax.legend(fontsize=7, loc="upper left")
        else:
            ax.clear()
            ax.set_axis_off()
            ax.set_title(name)
            ax.text(0.5, 0.5, "no guided pokes", transform=ax.transAxes, ha="center", va="center", fontsize=11)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return out


def policy_curves_figure(curve: dict, path: Path, title: str) -> Path:
    """Test RMSE (95 % intervals) of DbP RGB-D against the pokes collected, random and uncertainty-led, each with
    the best sensor baseline fitted on the same pokes (dashed), from the bench's `learning_curve` results."""
    fig, ax = plt.subplots(figsize=(6.8, 4.4))
    for policy, colour, dx in (("random", "tab:blue", 0.97), ("uncertainty", "tab:orange", 1.03)):
        pts = sorted((curve.get(policy) or {}).get("points") or [], key=lambda p: p["pokes"])
        if not pts:
            continue
        x = np.array([p["pokes"] for p in pts], float) * dx
        for key, style, what in (("dbp", "-o", "DbP RGB-D"), ("baseline", "--s", "best sensor baseline")):
            a = np.array([[np.nan if v is None else v for v in p[key]] for p in pts], float)
            ax.errorbar(x, a[:, 0], yerr=[a[:, 0] - a[:, 1], a[:, 2] - a[:, 0]], fmt=style, color=colour, capsize=3,
                        alpha=1.0 if key == "dbp" else 0.55, label=f"{policy}: {what}")
        crossing = curve[policy].get("crossing_pokes")
        if crossing is not None:
            ax.axvline(crossing * dx, color=colour, ls=":", lw=1, label=f"{policy}: DbP below the sensor from {crossing}")
    stages = curve.get("stages") or []
    ax.set(xscale="log", xlabel="pokes collected", ylabel="test RMSE (mm)", title=title)
    if stages:
        ax.set_xticks(stages, [str(s) for s in stages])
        ax.minorticks_off()
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
