"""The evaluation report: the paper's Table I layout in Markdown with intervals, the sections around it, and
`results.json`; its figures are `cell.evaluation.report_figures`' (re-exported here, `prediction_images` included).

`results.json` holds `datasets` (per item set, per method: its row, `rmse_mm` with `rmse_ci_mm` and `n` /
`episodes`), and for a benchmark `paired` (DbP RGB-D / best sensor baseline on the same pokes),
`discard`, `learning_curve`, `objectives` and `data`; `validate_results` is its schema.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cell.evaluation.report_figures import (  # noqa: F401 (the report's figures, importable from here)
    discard_band_figure,
    learning_curve_figure,
    prediction_images,
    qq_figure,
    qualitative_panel,
    signed_error_histograms,
    studentised_figure,
)

METHODS = {  # results.json key -> (group, row label), in the paper's order, then the added baselines
    "sls_raw": ("Structured light", "raw"),
    "sls_bc": ("Structured light", "BC"),
    "sls_bc_median": ("Structured light", "BC (median)"),
    "sls_gf": ("Structured light", "GF"),
    "sls_gf_bc": ("Structured light", "GF/BC"),
    "sls_gf_bc_median": ("Structured light", "GF/BC (median)"),
    "sls_cup_min": ("Structured light over the cup's footprint", "cup min"),
    "sls_cup_min_bc": ("Structured light over the cup's footprint", "cup min/BC"),
    "sls_cup_p10": ("Structured light over the cup's footprint", "cup p10"),
    "sls_cup_p10_bc": ("Structured light over the cup's footprint", "cup p10/BC"),
    "sls_cup_median": ("Structured light over the cup's footprint", "cup median"),
    "sls_cup_median_bc": ("Structured light over the cup's footprint", "cup median/BC"),
    "sls_image_median": ("Other baselines", "image median"),
    "sls_image_median_bc": ("Other baselines", "image median/BC"),
    "const_mean": ("Other baselines", "constant (train mean)"),
    "autoencoder": ("Autoencoder", "AE"),
    "autoencoder_bc": ("Autoencoder", "AE/BC"),
    "mdbp_rgb": ("DbP (ours)", "M-DbP, RGB"),
    "lldbp_rgb": ("DbP (ours)", "LL-DbP, RGB"),
    "mdbp_rgbd": ("DbP (ours)", "M-DbP, RGB-D"),
    "lldbp_rgbd": ("DbP (ours)", "LL-DbP, RGB-D"),
    "lldbp_beta_rgbd": ("DbP (ours)", "beta-NLL DbP, RGB-D"),
    "mdbp_prior_rgbd": ("DbP (ours)", "M-DbP, RGB-D, cup prior"),
}
# Fair baselines (model/baselines.py): each sensor row again on plausibility-masked depth, and the prior alone,
# listed before the autoencoder and DbP rows.
_FAIR = {**{f"{k}_masked": (f"{g}, plausibility-masked", f"{name} (masked)") for k, (g, name) in METHODS.items()
            if k.startswith("sls_")},
         "prior_cup_min": ("The prior alone (untrained, masked)", "footprint min"),
         "prior_cup_min_bc": ("The prior alone (untrained, masked)", "footprint min/BC"),
         "prior_cup_world": ("The prior alone (untrained, masked)", "base-frame footprint"),
         "prior_cup_world_bc": ("The prior alone (untrained, masked)", "base-frame footprint/BC"),
         "prior_cup_cross": ("The prior alone (untrained, masked)", "stops consistent with g (mean)"),
         "prior_cup_cross_bc": ("The prior alone (untrained, masked)", "stops consistent with g (mean)/BC")}
_CUT = list(METHODS).index("autoencoder")
METHODS = dict(list(METHODS.items())[:_CUT] + list(_FAIR.items()) + list(METHODS.items())[_CUT:])
DATASETS = ("consumer", "adversarial")
PAPER = {"consumer": (13.09, 17.80), "adversarial": (20.05, 145.41)}  # Table I: best DbP RGB-D, best sensor (mm)
TARGETS = {"adversarial": (0.45, 0.6), "consumer": (0.90, 1.0)}  # ratio at most, interval wholly below
DISCARD_TARGET = (0.2, 0.15)  # discarding this fraction lowers the RMSE by at least this much, interval above 0
TOP_LEVEL = ("datasets", "meta", "paired", "discard", "learning_curve", "objectives", "data")


def label(key: str) -> str:
    return METHODS.get(key, ("", key))[1]


# ------------------------------------------------------------------------------------------ schema
def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _interval_ok(where: str, triple) -> None:
    """[value, lo, hi] (or value with lo, hi): numbers or null, lo <= hi where both are numbers."""
    if not isinstance(triple, (list, tuple)) or len(triple) != 3:
        raise ValueError(f"{where}: must be [value, lo, hi]")
    for v in triple:
        if v is not None and not _number(v):
            raise ValueError(f"{where}: must hold finite numbers or null")
    if triple[1] is not None and triple[2] is not None and triple[1] > triple[2]:
        raise ValueError(f"{where}: lo > hi")


def validate_results(results: dict) -> None:
    """Raises ValueError naming the first field that breaks the results.json schema."""
    if set(results) - set(TOP_LEVEL) or "datasets" not in results:
        raise ValueError(f"results: top level must have 'datasets' (and optionally {', '.join(TOP_LEVEL[1:])})")
    for ds, methods in results["datasets"].items():
        if not isinstance(methods, dict):
            raise ValueError(f"results.datasets.{ds}: must be a mapping of methods")
        for m, row in methods.items():
            where = f"results.datasets.{ds}.{m}"
            if m not in METHODS:
                raise ValueError(f"{where}: unknown method (one of {', '.join(METHODS)})")
            for key in ("rmse_mm", "rmse_std_mm", "mae_mm", "n"):
                if key not in row:
                    raise ValueError(f"{where}.{key}: missing")
            for key in ("n", "episodes"):
                if key in row and (not isinstance(row[key], int) or isinstance(row[key], bool) or row[key] < 0):
                    raise ValueError(f"{where}.{key}: must be a count")
            for key in ("rmse_mm", "rmse_std_mm", "mae_mm"):
                v = row[key]
                if v is not None and not (_number(v) and v >= 0):
                    raise ValueError(f"{where}.{key}: must be a finite number >= 0 or null")
            if "rmse_ci_mm" in row:
                _interval_ok(f"{where}.rmse_ci_mm", [row["rmse_mm"], *row["rmse_ci_mm"]] if isinstance(row["rmse_ci_mm"], list)
                             and len(row["rmse_ci_mm"]) == 2 else None)
    for ds, p in results.get("paired", {}).items():
        for key in ("dbp", "baseline"):
            if p.get(key) not in METHODS:
                raise ValueError(f"results.paired.{ds}.{key}: unknown method {p.get(key)!r}")
        _interval_ok(f"results.paired.{ds}", [p.get("ratio"), p.get("lo"), p.get("hi")])
        if not isinstance(p.get("n"), int) or p["n"] < 0:
            raise ValueError(f"results.paired.{ds}.n: must be a count")
    for ds, c in results.get("learning_curve", {}).items():
        for i, pt in enumerate(c.get("points", [])):
            if not isinstance(pt.get("train_n"), int) or pt["train_n"] < 0:
                raise ValueError(f"results.learning_curve.{ds}.points[{i}].train_n: must be a count")
            for key in ("dbp", "baseline"):
                _interval_ok(f"results.learning_curve.{ds}.points[{i}].{key}", pt.get(key))


def combine_seeds(per_seed: list[dict]) -> dict:
    """Mean and standard deviation over seeds of per-seed point metrics (rmse_mm, mae_mm, bias_mm, n)."""
    rm = np.array([r["rmse_mm"] for r in per_seed], float)
    ma = np.array([r["mae_mm"] for r in per_seed], float)
    bias = np.array([r.get("bias_mm", np.nan) for r in per_seed], float)
    return {"rmse_mm": float(rm.mean()), "rmse_std_mm": float(rm.std(ddof=1)) if len(rm) > 1 else 0.0,
            "mae_mm": float(ma.mean()), "mae_std_mm": float(ma.std(ddof=1)) if len(ma) > 1 else 0.0,
            "bias_mm": float(np.nanmean(bias)) if np.isfinite(bias).any() else None,
            "n": int(per_seed[0]["n"]), "seeds": len(per_seed)}


def single(metrics: dict) -> dict:
    """A deterministic method's row: its metrics with a zero spread."""
    return {**metrics, "rmse_std_mm": 0.0 if metrics.get("rmse_mm") is not None else None}


# ------------------------------------------------------------------------------------------- tables
def _f(x, fmt: str = ".1f") -> str:
    return "-" if x is None else format(x, fmt)


def _cell(row: dict | None, key: str) -> str:
    if not row or row.get(key) is None:
        return "-"
    std = row.get(key.replace("_mm", "_std_mm"))
    return f"{row[key]:.1f} ± {std:.1f}" if std and row.get("seeds", 1) > 1 else f"{row[key]:.1f}"


def _rows_in_order(results: dict, ds_names: list[str]):
    group = None
    for key, (g, name) in METHODS.items():
        if not any(key in results["datasets"][d] for d in ds_names):
            continue
        yield key, name, g if g != group else None
        group = g


def table_markdown(results: dict) -> str:
    """Table I. With intervals (a benchmark's results): per item set RMSE [95 % CI], the seed spread, MAE and
    n (test pokes / episodes); without (a hand-made results dict): RMSE and MAE, the spread after ±."""
    ds_names = [d for d in DATASETS if d in results["datasets"]] + [d for d in results["datasets"] if d not in DATASETS]
    full = any("rmse_ci_mm" in r for d in ds_names for r in results["datasets"][d].values())
    per = 4 if full else 2
    if full:
        head = "| method | " + " | ".join(f"{d} RMSE (mm) [95 % CI] | ± seeds | MAE (mm) | n (pokes / episodes)" for d in ds_names) + " |"
    else:
        head = "| method | " + " | ".join(f"{d} RMSE (mm) | {d} MAE (mm)" for d in ds_names) + " |"
    lines = [head, "|" + "---|" * (1 + per * len(ds_names))]
    for key, name, new_group in _rows_in_order(results, ds_names):
        if new_group:
            lines.append(f"| **{new_group}** |" + " |" * (per * len(ds_names)))
        cells = []
        for d in ds_names:
            row = results["datasets"][d].get(key)
            if not full:
                cells += [_cell(row, "rmse_mm"), _cell(row, "mae_mm")]
            elif not row:
                cells += ["-"] * 4
            else:
                ci = row.get("rmse_ci_mm") or [None, None]
                seeds = row.get("seeds", 1)
                cells += [f"{_f(row['rmse_mm'])} [{_f(ci[0])}, {_f(ci[1])}]",
                          f"± {row['rmse_std_mm']:.1f} ({seeds} seeds)" if seeds > 1 else "-",
                          _f(row.get("mae_mm")), f"{row['n']} / {row.get('episodes', '-')}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if full:
        foot = ("Intervals: 95 % two-stage cluster bootstrap (test episodes, then pokes within them). DbP rows: the "
                "RMSE of all seeds' predictions pooled (the root of their mean squared error), its interval, and the "
                "standard deviation of the per-seed RMSEs. Every baseline is fitted on the training stores' train split.")
    else:
        ns = ", ".join(f"{d}: {next(iter(results['datasets'][d].values()))['n']} test picks" for d in ds_names
                       if results["datasets"][d])
        foot = f"({ns}; DbP rows: mean ± standard deviation over seeds.)"
    return "\n".join(lines) + f"\n\n{foot}\n"


# ----------------------------------------------------------------------------------------- sections
def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def headline_markdown(results: dict) -> list[str]:
    """The ratio DbP RGB-D / best sensor baseline per item set against the issue's targets and the paper's."""
    lines = ["## DbP RGB-D against the best baseline: sensor, plausibility-masked sensor, prior alone or constant (same test pokes)", ""]
    for ds, p in results.get("paired", {}).items():
        rows = results["datasets"][ds]
        text = (f"- **{ds}**: {label(p['dbp'])} ({_f(rows[p['dbp']]['rmse_mm'])} mm) / {label(p['baseline'])} "
                f"({_f(rows[p['baseline']]['rmse_mm'])} mm) = **{_f(p['ratio'], '.2f')} [{_f(p['lo'], '.2f')}, "
                f"{_f(p['hi'], '.2f')}]** (paired bootstrap; {p['n']} pokes in {p['episodes']} episodes; "
                f"{p.get('seeds', 1)} seed(s) pooled). Both chosen on the training stores, never on test: the DbP "
                f"variant by {p.get('dbp_chosen_by', '-')}, the baseline by {p.get('baseline_chosen_by', '-')}.")
        if ds in PAPER:
            a, b = PAPER[ds]
            text += f" The paper: {a} / {b} = {a / b:.2f}."
        if ds in TARGETS and p["ratio"] is not None:
            want, below = TARGETS[ds]
            ratio_ok, ci_ok = p["ratio"] <= want, p["hi"] is not None and p["hi"] < below
            parts = ([] if ratio_ok else [f"the ratio is {p['ratio'] - want:.2f} above {want:.2f}"]) + \
                ([] if ci_ok else [f"the interval reaches {_f(p['hi'], '.2f')}, not below {below:.2f}"])
            text += (f" Target: <= {want:.2f} with the interval wholly below {below:.2f}: "
                     + ("**met**." if not parts else f"**missed**: {'; '.join(parts)}."))
        lines.append(text)
    frac, want = DISCARD_TARGET
    for ds, methods in results.get("discard", {}).items():
        key = results.get("paired", {}).get(ds, {}).get("dbp")
        band = methods.get(key)
        if not band or frac not in band["fractions"]:
            continue
        i = band["fractions"].index(frac)
        reds = [s["reduction"][i] for s in band["per_seed"]]
        met = sum(1 for r in reds if r[0] is not None and r[0] >= want and r[1] is not None and r[1] > 0)
        text = ", ".join(f"{_pct(r[0])} [{_pct(r[1])}, {_pct(r[2])}]" for r in reds)
        lines.append(f"- **{ds}**: discarding the {_pct(frac)} most uncertain test pokes lowers {label(key)}'s RMSE by "
                     f"{text} (per seed). Target: >= {_pct(want)} with the interval excluding 0: met by {met} of {len(reds)} seed(s).")
    return lines + [""]


def objectives_markdown(results: dict) -> list[str]:
    obj = results.get("objectives")
    if not obj:
        return []
    lines = ["## What each DbP row minimises", ""]
    lines += [f"- {label(k)}: {text}" for k, text in obj.get("rows", {}).items()]
    if obj.get("jv_reaches"):
        lines += ["", f"J_V's target is stop-gradient(r^2), so its gradient never moves Z_hat through the residual. Measured "
                      f"on the network: J_V reaches {', '.join(obj['jv_reaches'])} (V_hat's head, and through V_hat the "
                      f"shared trunk Z_hat is read from) and not {', '.join(obj['jv_misses']) or 'nothing'}; J_Z reaches "
                      f"{', '.join(obj['jz_reaches'])} and not {', '.join(obj['jz_misses']) or 'nothing'}."]
    return lines + [""]


def baselines_markdown(results: dict) -> list[str]:
    """Each baseline's fitted parameters (train split) and its validation and train RMSE."""
    lines = ["## Baselines: fitted on the train split", "",
             "| item set | baseline | sigma (px) [grid] | bias (mm) | train RMSE (mm) | validation RMSE (mm) |", "|---|---|---|---|---|---|"]
    any_row = False
    for ds, rows in results["datasets"].items():
        for k, r in rows.items():
            if "train_rmse_mm" not in r:
                continue
            any_row = True
            sigma = "-" if "sigma_px" not in r else (f"{r['sigma_px']:.3g} [{r['sigma_grid_px'][0]:g}, {r['sigma_grid_px'][1]:g}]"
                                                    + (" **edge**" if r.get("at_grid_edge") else ""))
            lines.append(f"| {ds} | {label(k)} | {sigma} | {_f(r.get('bias_correction_mm'))} | {_f(r['train_rmse_mm'])} | "
                         f"{_f(r.get('val_rmse_mm'))} |")
    return lines + [""] if any_row else []


def learning_curve_markdown(results: dict) -> list[str]:
    curves = results.get("learning_curve") or {}
    if not curves:
        return []
    lines = ["## Learning curve", ""]
    for ds, c in curves.items():
        lines += [f"**{ds}**: {label(c['dbp'])} (seed {c.get('seed', 0)}) and {label(c['baseline'])} (refitted on each "
                  "subset), trained on the first pokes of the training stores; test RMSE (mm) [95 % CI].", "",
                  "| train pokes | epochs | DbP | baseline |", "|---|---|---|---|"]
        for p in c["points"]:
            d, b = p["dbp"], p["baseline"]
            lines.append(f"| {p['train_n']} | {p.get('epochs', '-')} | {_f(d[0])} [{_f(d[1])}, {_f(d[2])}] | "
                         f"{_f(b[0])} [{_f(b[1])}, {_f(b[2])}] |")
        x = c.get("crossing_train_n")
        lines += ["", f"DbP's interval lies wholly below the baseline's from {x} train pokes on." if x is not None else
                  "DbP's interval never lies wholly below the baseline's over these sizes.", ""]
    return lines


def discard_markdown(results: dict) -> list[str]:
    bands = results.get("discard") or {}
    if not bands:
        return []
    lines = ["## Discarding the most uncertain test pokes", "", "Relative RMSE reduction [95 % CI], per seed.", ""]
    for ds, methods in bands.items():
        fr = next(iter(methods.values()))["fractions"]
        lines += [f"**{ds}**", "", "| method | seed | " + " | ".join(_pct(f) for f in fr[1:]) + " |",
                  "|---|---|" + "---|" * (len(fr) - 1)]
        for k, band in methods.items():
            for s, seed in enumerate(band["per_seed"]):
                lines.append(f"| {label(k)} | {s} | " + " | ".join(f"{_pct(r[0])} [{_pct(r[1])}, {_pct(r[2])}]"
                                                                for r in seed["reduction"][1:]) + " |")
        lines.append("")
    return lines


def data_markdown(results: dict) -> list[str]:
    data = results.get("data") or {}
    if not data:
        return []
    lines = ["## Data", "", "| item set | train pokes | validation pokes | test pokes | test episodes | train sim seeds | test sim seed |",
             "|---|---|---|---|---|---|---|"]
    for ds, d in data.items():
        lines.append(f"| {ds} | {d['train_n']} | {d['val_n']} | {d['test_n']} | {d['test_episodes']} | "
                     f"{', '.join(map(str, d['train_seeds']))} | {d['test_seed']} |")
    return lines + ["", "The test pokes are a collection of their own (its own sim seed); the training stores' own test "
                        "episodes are not read. The DbP variant of the headline is chosen on the training stores' validation "
                        "split, the best baseline (of every sensor row, plain and plausibility-masked, the prior alone and "
                        "the constant) on their train and validation pokes.", ""]


def write_report(out: Path, results: dict, figures: dict[str, list[Path]], notes: list[str]) -> Path:
    validate_results(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    meta = results.get("meta", {})
    lines = ["# Depth by Poking: evaluation", ""]
    if meta:
        lines += [f"- {k}: {v}" for k, v in meta.items() if k != "models"] + [""]
    lines += headline_markdown(results) if results.get("paired") else []
    lines += ["## Table I (test pokes)", "", table_markdown(results), ""]
    for section in (objectives_markdown, data_markdown, baselines_markdown, learning_curve_markdown, discard_markdown):
        lines += section(results)
    for ds, paths in figures.items():
        lines += [f"## {ds}: figures", ""] + [f"![{p.stem}]({p.relative_to(out)})" for p in paths] + [""]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
