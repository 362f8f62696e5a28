"""`cell benchmark`'s measurements for one item set: every method at the same test pokes, with intervals.

The test pokes are every usable poke of the item set's own test collection (`cell.bench_collect`); every
parameter of a baseline is fitted on the training stores' train split, and every choice is made without the
test pokes: the DbP RGB-D variant the headline ratio and the learning curve use on the validation split, the
best baseline (of every sensor row, plain and plausibility-masked, the prior alone and the constant) on the train and
validation pokes together (`best_baseline` says why). The masked rows need the training stores' `cell_geometry`
(model/geometry.py); without it there are none.
Every RMSE carries a 95 % two-stage cluster bootstrap interval (test episodes, then pokes: `model.stats`);
a DbP row with several training seeds is the RMSE of all its seeds' predictions pooled (the root of their
mean squared error), its interval that statistic's, and the standard deviation of the per-seed RMSEs its
second spread.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BAND_FRACTIONS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)  # discard fractions with bootstrap bands


@dataclass
class SetData:
    """One item set's evaluation data: full-resolution splits for the baselines, test tensors per size."""

    name: str
    train_roots: list[str]
    test_root: str
    exclude: tuple[str, ...]
    test_records: list[dict]
    test: object  # model.baselines.Split (fx, episodes)
    train: object
    val: object | None
    test_split: str | None = None  # the test store's records read (None: all of a test collection)
    geometry: object | None = None  # the training stores' model.geometry.CellGeometry (None: no masked rows)
    _tensors: dict = field(default_factory=dict)

    @property
    def z(self) -> np.ndarray:
        return self.test.z

    @property
    def episodes(self) -> np.ndarray:
        return self.test.episodes

    def tensors(self, size: tuple[int, int]):
        """The test pokes at a model's input size (decoded once per size)."""
        from model.data import PokeDataset, TensorSet
        size = tuple(size)
        if size not in self._tensors:
            ds = PokeDataset(self.test_root, self.test_split, None, exclude_reasons=self.exclude, size=size)
            if [r["uid"] for r in ds.records] != [r["uid"] for r in self.test_records]:
                raise RuntimeError(f"{self.test_root}: the test store changed during the evaluation")
            self._tensors[size] = TensorSet.from_dataset(ds)
        return self._tensors[size]


def load_set(name: str, train_roots: list[Path], test_root: Path, exclude) -> SetData:
    from model.baselines import split_from_records
    from model.data import read_records
    from model.geometry import stores_geometry
    exclude = tuple(exclude)
    geom, _ = stores_geometry(train_roots)
    test_records = read_records(test_root, None, exclude_reasons=exclude)
    train = [r for root in train_roots for r in read_records(root, "train", exclude_reasons=exclude)]
    val = [r for root in train_roots for r in read_records(root, "val", exclude_reasons=exclude)]
    if len(test_records) < 5 or not train:
        raise ValueError(f"[{name}] {len(train)} train and {len(test_records)} test pokes: collect more")
    return SetData(name, [str(r) for r in train_roots], str(test_root), exclude, test_records,
                   split_from_records(test_records, geom), split_from_records(train, geom),
                   split_from_records(val, geom) if val else None, geometry=geom)


# ---------------------------------------------------------------------------------------- rows
def clean(x):
    """JSON-safe: numpy scalars as Python numbers, NaN and inf as None, recursively."""
    if isinstance(x, dict):
        return {k: clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def with_interval(row: dict, err_mm: np.ndarray, episodes: np.ndarray, n_boot: int, seed: int) -> dict:
    """`row` with `rmse_ci_mm` (95 % bootstrap interval of the RMSE of `err_mm`) and `episodes` (test
    episodes holding its finite errors)."""
    from model.stats import bootstrap_rmse
    ci = bootstrap_rmse(err_mm, episodes, n=n_boot, seed=seed)
    ok = np.isfinite(err_mm)
    return {**row, "rmse_ci_mm": [ci.lo, ci.hi], "episodes": int(len(np.unique(episodes[ok])))}


def baseline_rows(d: SetData, cup_diameter: float, n_boot: int, seed: int) -> tuple[dict, dict]:
    """Every sensor baseline's row (fitted on train, its validation RMSE beside) and its test predictions (m)."""
    from model.baselines import sensor_baselines
    from model.report import single
    val = sensor_baselines(d.train, d.val, cup_diameter=cup_diameter) if d.val is not None else {}
    rows, preds = {}, {}
    for key, m in sensor_baselines(d.train, d.test, cup_diameter=cup_diameter, with_pred=True).items():
        preds[key] = m.pop("pred")
        rows[key] = with_interval({**single(m), "val_rmse_mm": val.get(key, {}).get("rmse_mm")},
                                  (preds[key] - d.z) * 1000, d.episodes, n_boot, seed)
    return rows, preds


def best_baseline(rows: dict, n_train: int, n_val: int) -> tuple[str, str]:
    """The baseline with the lowest RMSE over the train and validation pokes together, among every row: the sensor's
    (sls_*, plain and masked), the prior alone (prior_*) and the constant (const_mean). Each is fitted on train with
    one or two parameters, so its train RMSE is next to unbiased, and the validation split alone is too small a
    sample of heavy-tailed errors to choose on: one mirror more or less decides."""
    def pooled(r: dict) -> float:
        parts = [(n_train, r.get("train_rmse_mm")), (n_val, r.get("val_rmse_mm"))]
        parts = [(n, e) for n, e in parts if n and e is not None]
        return float(np.sqrt(sum(n * e**2 for n, e in parts) / sum(n for n, _ in parts))) if parts else np.inf
    scored = {k: pooled(r) for k, r in rows.items() if k.startswith(("sls_", "prior_", "const_"))}
    return min(scored, key=scored.get), "RMSE over the train and validation pokes"


def predict_test(d: SetData, model_path: str, device) -> dict[str, np.ndarray]:
    """Z_hat and V_hat of a saved model at the test pokes, at its own input size."""
    import torch

    from model.io import load_model
    from model.metrics import predict_points
    net, header = load_model(model_path, device)
    ts = d.tensors(header["input_size"])
    p = predict_points(net, ts.batches(torch.arange(len(ts)), 64), device)
    if not np.allclose(p["z"], d.z):
        raise RuntimeError(f"{model_path}: test pokes out of order")
    return p


def autoencoder_rows(d: SetData, result: dict, device, n_boot: int, seed: int) -> dict:
    from model.metrics import point_metrics
    from model.report import single
    z_hat = predict_test(d, result["model"], device)["z_hat"]
    bias = float(result["bias_m"])
    rows = {}
    for key, pred, extra in (("autoencoder", z_hat, {}), ("autoencoder_bc", z_hat + bias, {"bias_correction_mm": bias * 1e3})):
        rows[key] = with_interval({**single(point_metrics(pred, d.z)), **extra}, (pred - d.z) * 1000, d.episodes, n_boot, seed)
    return rows


def pooled_error(errs_mm: list[np.ndarray]) -> np.ndarray:
    """Per poke, the root of the seeds' mean squared error: its RMSE over any set of pokes is the RMSE of all the
    seeds' predictions there, so one bootstrap resample serves every seed (a paired interval over seeds)."""
    return np.sqrt(np.mean(np.square(errs_mm), axis=0))


def dbp_row(d: SetData, points: list[dict], results: list[dict], n_boot: int, seed: int, objective: str) -> dict:
    from model.metrics import point_metrics
    from model.report import combine_seeds
    per_seed = [point_metrics(p["z_hat"], d.z) for p in points]
    row = combine_seeds(per_seed)
    pooled = pooled_error([(p["z_hat"] - d.z) * 1000 for p in points])
    vals = [r["metrics"].get("val_rmse_mm") for r in results]
    row.update(rmse_seed_mean_mm=row["rmse_mm"], rmse_mm=float(np.sqrt(np.mean(pooled**2))),
               per_seed_rmse_mm=[m["rmse_mm"] for m in per_seed], objective=objective,
               val_rmse_mm=float(np.mean(vals)) if all(v is not None for v in vals) else None,
               train_n=results[0]["metrics"].get("train_n"), train_seconds=[round(r.get("seconds", 0.0), 1) for r in results])
    gt = [point_metrics(p["z_hat"], p["gt"])["rmse_mm"] for p in points]
    if all(g is not None for g in gt):
        row["gt_rmse_mm"] = float(np.mean(gt))
    return with_interval(row, pooled, d.episodes, n_boot, seed)


def paired(d: SetData, dbp_key: str, dbp_errs: list[np.ndarray], base_key: str, base_pred: np.ndarray, n_boot: int,
           seed: int, chosen_by: dict) -> dict:
    """RMSE(DbP) / RMSE(baseline) on the pokes where both predict, with its paired bootstrap interval."""
    from model.stats import paired_ratio
    base_err = (base_pred - d.z) * 1000
    dbp = pooled_error(dbp_errs)
    r = paired_ratio(dbp, base_err, d.episodes, n=n_boot, seed=seed)
    ok = np.isfinite(dbp) & np.isfinite(base_err)
    return {"dbp": dbp_key, "baseline": base_key, "ratio": r.value, "lo": r.lo, "hi": r.hi, "n": int(ok.sum()),
            "episodes": int(len(np.unique(d.episodes[ok]))), "seeds": len(dbp_errs), **chosen_by}


def n_val(d: SetData) -> int:
    return 0 if d.val is None else len(d.val.z)


def discard_bands(d: SetData, points: list[dict], n_boot: int, seed: int) -> dict:
    """Per seed: RMSE (mm) and its relative reduction after discarding the most uncertain fractions, with bands."""
    from model.stats import discard_band
    out = {"fractions": list(BAND_FRACTIONS), "per_seed": []}
    for p in points:
        band = discard_band((p["z_hat"] - d.z) * 1000, p["v_hat"], d.episodes, BAND_FRACTIONS, n=n_boot, seed=seed)
        out["per_seed"].append({k: [list(band[k][f]) for f in BAND_FRACTIONS] for k in ("rmse", "reduction")})
    return out


def curve_point(d: SetData, pokes: int, result: dict, points: dict, base_rows: dict, base_pred, n_boot: int, seed: int) -> dict:
    """A learning-curve point: DbP's and the baseline's test RMSE (intervals) after `pokes` training pokes."""
    from model.stats import bootstrap_rmse
    dbp = bootstrap_rmse((points["z_hat"] - d.z) * 1000, d.episodes, n=n_boot, seed=seed)
    base = bootstrap_rmse((base_pred - d.z) * 1000, d.episodes, n=n_boot, seed=seed)
    return {"pokes": pokes, "train_n": result["metrics"].get("train_n"), "dbp": list(dbp), "baseline": list(base),
            "baseline_params": {k: base_rows[k] for k in ("sigma_px", "bias_correction_mm") if k in base_rows},
            "seconds": round(result.get("seconds", 0.0), 1)}


def refit_baseline(d: SetData, subset_roots: list[Path], key: str, cup_diameter: float):
    """The baseline `key` fitted on a learning-curve subset's train split: its row and test predictions."""
    from model.baselines import sensor_baselines, split_from_records
    from model.data import read_records
    recs = [r for root in subset_roots for r in read_records(root, "train", exclude_reasons=d.exclude)]
    row = sensor_baselines(split_from_records(recs, d.geometry), d.test, cup_diameter=cup_diameter, with_pred=True)[key]
    return row, row.pop("pred")


# ---------------------------------------------------------------------------------- J_V's reach
def objective_reach() -> dict[str, list[str]]:
    """Which parameter groups of the network the M-DbP terms' gradients reach, measured on a small RGB-D
    network: J_V's target is stop-gradient(r^2), so it reaches V_hat's head and the shared trunk through
    V_hat, and not Z_hat's head."""
    import torch

    from model.losses import gather_at, jv_loss, jz_loss
    from model.network import build_network
    torch.manual_seed(0)
    net = build_network("small", True, 0.1, 0.8, None, True)
    rgb = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    depth = 0.7 + 0.1 * torch.rand(2, 1, 32, 32)
    g, z = torch.zeros(2, 2), torch.tensor([0.75, 0.8])

    def reach(term: str) -> tuple[list[str], list[str]]:
        net.zero_grad(set_to_none=True)
        zh, vh = net(rgb, depth)
        zg, vg = gather_at(zh, g)[:, 0], gather_at(vh, g)[:, 0]
        loss = jv_loss(zg, vg, z, 0.1) if term == "jv" else jz_loss(zg, z, torch.ones(2), 0.1)
        loss.backward()
        groups: dict[str, bool] = {}
        for name, p in net.named_parameters():
            top = name.split(".")[0]
            groups[top] = groups.get(top, False) or (p.grad is not None and bool(p.grad.abs().sum() > 0))
        return sorted(k for k, v in groups.items() if v), sorted(k for k, v in groups.items() if not v)
    jv_in, jv_out = reach("jv")
    jz_in, jz_out = reach("jz")
    return {"jv_reaches": jv_in, "jv_misses": jv_out, "jz_reaches": jz_in, "jz_misses": jz_out}


# -------------------------------------------------------------------------------------- figures
def figures(d: SetData, out: Path, errors: dict, studentised: dict, bands: dict, curve: dict | None,
            panel_model: str | None, curve_names: tuple[str, str]) -> list[Path]:
    """One item set's figures; the dicts are keyed by display name."""
    from model.data import load_frame
    from model.inference import Predictor
    from model.report import (
        discard_band_figure,
        learning_curve_figure,
        qq_figure,
        qualitative_panel,
        signed_error_histograms,
        studentised_figure,
    )
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    n = d.name
    paths = [signed_error_histograms(errors, fig_dir / f"{n}_signed_errors.png", f"{n}: signed test errors"),
             studentised_figure(studentised, fig_dir / f"{n}_studentised.png", f"{n}: studentised residuals"),
             discard_band_figure(bands, fig_dir / f"{n}_discard.png", f"{n}: discarding the most uncertain test pokes"),
             qq_figure(studentised, fig_dir / f"{n}_qq.png", f"{n}: Q-Q of studentised residuals")]
    if curve and curve.get("points"):
        paths.append(learning_curve_figure(curve, fig_dir / f"{n}_learning_curve.png", f"{n}: learning curve", curve_names))
    if panel_model:
        rec = d.test_records[0]
        rgb, depth = load_frame(rec)
        z, v = Predictor.load(panel_model, "cpu").predict(rgb, depth)
        g = np.array([[r["g_u"], r["g_v"]] for r in d.test_records if r["uid"] == rec["uid"]])
        paths.append(qualitative_panel(rgb, depth, z, v, fig_dir / f"{n}_qualitative.png",
                                       f"{n}: M-DbP RGB-D on a test frame (+: its poke)", g))
    return paths
