"""Sensor baselines at the grasp points, every parameter fitted on the train split only.

The paper's Table I rows: raw, BC (a constant bias), GF (a hole-aware Gaussian filter, its width chosen on
the train split from a grid wide enough to hold the optimum) and GF/BC; each bias both as a mean and as
a median. And the baselines a reviewer asks for: a constant (the train mean label), the per-image median
of the sensor over the whole image, and the sensor reduced over the suction cup's footprint: the cup stops
where its rim first touches, so the minimum (or a low percentile) of the sensor depth within the cup's
disc around g is a physically informed reading. Everything works on sensor depth maps and grasp pixels.

Fair baselines (issue 24): a sensor reading the cell's geometry rules out (behind the empty bin's surface, nearer
than the tallest item allows; model/geometry.py) is a hole for the model, so it is one for the baselines too.
Where the splits carry their plausibility-masked depths (`split_from_records(..., geometry)`), every sensor row
has a `_masked` twin fitted the same way on them, and `prior_cup_min` (and `_bc`) is the prior alone, untrained:
what a `cup_min_residual` network predicts before training (model/prior.py's footprint minimum of the masked
depth at g, the image's masked median where the disc is all holes, bounded as the network bounds it);
`prior_cup_world` (and `_bc`) the same for `cup_world_residual` (the cup's footprint in the base frame), and
`prior_cup_cross` (and `_bc`) for `cup_cross_residual` (the mean of the stops consistent with a contact seen at g).
`best_baseline` chooses among every row, the constant included.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from kinematics.footprint import CUP_DIAMETER_M, cup_radius_px, footprint_values  # noqa: F401 (model.baselines' public names)
from model.data import load_frame, open_store, sensor_at
from model.geometry import DEFAULT_MARGIN, masked_depths
from model.metrics import point_metrics
from model.prior import footprint_min_np

GF_SIGMAS_PX = tuple(float(0.5 * 2 ** (k / 2)) for k in range(17))  # 0.5 .. 128 px, a factor sqrt(2) apart
CUP_REDUCTIONS = {"min": 0.0, "p10": 0.1, "median": 0.5}  # row suffix -> quantile of the footprint's depths


@dataclass
class Split:
    depths: list[np.ndarray]  # sensor depth maps (metres, NaN or 0 holes), one per poke, at the frame's resolution
    g: np.ndarray  # (N, 2) grasp pixels (u, v) in that frame; integers are pixel centres
    z: np.ndarray  # (N,) labels: contact depth along the optical axis (m)
    fx: np.ndarray | None = None  # (N,) focal length (px) of each frame: needed for the cup-footprint rows
    episodes: np.ndarray | None = None  # (N,) episode labels, for the cluster bootstrap (model.stats)
    masked: list[np.ndarray] | None = None  # `depths` with the readings the cell's geometry rules out as NaN
    world: np.ndarray | None = None  # (N,) the base-frame footprint prior at g on the masked depths (`world_prior_at_points`)
    cross: np.ndarray | None = None  # (N,) the crossings' mean there (`world_prior_at_points(..., reading="cross")`)


def split_from_records(records: list[dict], geometry=None, margin: float = DEFAULT_MARGIN,
                       cup_radius: float = CUP_DIAMETER_M / 2) -> Split:
    """A Split of store records (model.data.read_records / PokeDataset.records): full-resolution depth,
    grasp pixel, label, the frame's fx from its row's intrinsics, and episodes numbered uniquely across
    the stores the records come from; with `geometry` (model.geometry.CellGeometry) also the masked depths."""
    fx_by_store: dict[str, dict[int, float]] = {}
    for root in {r["root"] for r in records}:
        with open_store(root) as store:
            fx_by_store[root] = {int(row["id"]): float(row["intrinsics"]["fx"]) for row in store.rows(("id", "intrinsics"))}
    episode_ids: dict[tuple[str, int], int] = {}
    episodes = [episode_ids.setdefault((r["root"], int(r["episode"])), len(episode_ids)) for r in records]
    depths = [load_frame(r)[1] for r in records]
    masked = None if geometry is None else masked_depths(geometry, records, depths, margin)
    world = cross = None
    if geometry is not None:
        world, cross = world_prior_at_points(geometry, records, masked, cup_radius, readings=("visible", "cross"))
    return Split(depths, np.array([(r["g_u"], r["g_v"]) for r in records], np.float64).reshape(-1, 2),
                 np.array([r["z_cam"] for r in records], np.float64),
                 fx=np.array([fx_by_store[r["root"]][int(r["id"])] for r in records], np.float64), episodes=np.array(episodes),
                 masked=masked, world=world, cross=cross)


def _valid(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0)


def gaussian_filter_depth(depth: np.ndarray, sigma_px: float) -> np.ndarray:
    """Normalised convolution: blur(depth * valid) / blur(valid), so holes neither pull the result to
    zero nor spread NaN; pixels with no valid neighbours within reach stay NaN. Outside the image counts
    as a hole (zero padding of both), as `gaussian_at_points` computes it."""
    valid = _valid(depth).astype(np.float32)
    d0 = np.where(valid > 0, depth, 0.0).astype(np.float32)
    k = 2 * int(np.ceil(3 * sigma_px)) + 1
    num = cv2.GaussianBlur(d0, (k, k), sigma_px, borderType=cv2.BORDER_CONSTANT)
    den = cv2.GaussianBlur(valid, (k, k), sigma_px, borderType=cv2.BORDER_CONSTANT)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-6), np.nan).astype(np.float32)


def _pixel(u: float, v: float, w: int, h: int) -> tuple[int, int]:
    """The pixel (column, row) nearest to (u, v), clamped into the image (as model.data.sensor_at)."""
    return min(max(int(round(u)), 0), w - 1), min(max(int(round(v)), 0), h - 1)


def gaussian_at_points(depths: list[np.ndarray], g: np.ndarray, sigmas) -> np.ndarray:
    """`gaussian_filter_depth(depth, s)` read at each grasp pixel, for every width in `sigmas`: (S, N).
    Evaluated only at the pixel (a separable weighted sum over the kernel's window), so a 128 px filter
    costs one pass over the image rather than a full-image blur. Where the filter has no valid data in
    reach, the raw reading (`sensor_at`, nearest valid ring) stands in, so every filtered row covers the
    same points as the raw one."""
    kernels = [(int(np.ceil(3 * s)), cv2.getGaussianKernel(2 * int(np.ceil(3 * s)) + 1, s).ravel()) for s in sigmas]
    out = np.full((len(kernels), len(depths)), np.nan)
    for i, (depth, (u, v)) in enumerate(zip(depths, g)):
        h, w = depth.shape
        c, r = _pixel(u, v, w, h)
        valid = _valid(depth)
        num_img, den_img = np.where(valid, depth, 0.0).astype(np.float64), valid.astype(np.float64)
        for j, (rad, k) in enumerate(kernels):
            r0, r1, c0, c1 = max(r - rad, 0), min(r + rad + 1, h), max(c - rad, 0), min(c + rad + 1, w)
            wy, wx = k[r0 - r + rad:r1 - r + rad], k[c0 - c + rad:c1 - c + rad]
            den = wy @ den_img[r0:r1, c0:c1] @ wx
            if den > 1e-3:
                out[j, i] = (wy @ num_img[r0:r1, c0:c1] @ wx) / den
    missing = ~np.isfinite(out)
    if missing.any():
        raw = at_points([depths[i] for i in np.flatnonzero(missing.any(0))], g[missing.any(0)])
        fill = np.full(len(depths), np.nan)
        fill[missing.any(0)] = raw
        out = np.where(missing, fill[None, :], out)
    return out


def at_points(depths: list[np.ndarray], g: np.ndarray) -> np.ndarray:
    """Sensor value at each grasp pixel (nearest valid ring, see model.data.sensor_at)."""
    return np.array([sensor_at(d, u, v) for d, (u, v) in zip(depths, g)], np.float64)


def cup_footprint_depths(depths: list[np.ndarray], g: np.ndarray, fx: np.ndarray, cup_diameter: float = CUP_DIAMETER_M,
                         quantiles=tuple(CUP_REDUCTIONS.values())) -> np.ndarray:
    """The sensor depth reduced over the cup's footprint, for each quantile (0 = the minimum, 0.5 = the
    median): (Q, N). The footprint is the disc of the cup's diameter around g at the sensed depth (the raw
    reading at g), radius fx * (d / 2) / z_sensed. A disc with no valid pixel gives the raw reading; no
    raw reading (no valid pixel near g) gives NaN, as the raw row."""
    q = np.asarray(quantiles, np.float64)
    out = np.full((len(q), len(depths)), np.nan)
    for i, (depth, (u, v), f) in enumerate(zip(depths, g, fx)):
        z_sensed = sensor_at(depth, u, v)
        if not np.isfinite(z_sensed):
            continue
        values = footprint_values(depth, u, v, cup_radius_px(f, z_sensed, cup_diameter))
        out[:, i] = np.quantile(values, q) if len(values) else z_sensed
    return out


def image_medians(depths: list[np.ndarray]) -> np.ndarray:
    """The median of each image's valid sensor depth over the WHOLE image (bin walls and floor included:
    the record has no bin mask). NaN for an image with no valid pixel."""
    return np.array([float(np.median(d[_valid(d)])) if _valid(d).any() else np.nan for d in depths], np.float64)


def fit_bias(pred: np.ndarray, z: np.ndarray, how: str = "mean") -> float:
    """The constant added to the prediction: the mean of z - pred (which minimises squared error on these
    points) or, with how="median", its median (robust to the few pokes where the sensor is far off)."""
    pred, z = np.asarray(pred, np.float64), np.asarray(z, np.float64)
    ok = np.isfinite(pred) & np.isfinite(z)
    if not ok.any():
        return 0.0
    if how not in ("mean", "median"):
        raise ValueError(f"bias correction {how!r}: mean or median")
    return float(np.mean(z[ok] - pred[ok]) if how == "mean" else np.median(z[ok] - pred[ok]))


def _best_width(filtered_train: np.ndarray, z: np.ndarray, bc: str | None) -> int:
    """The index of the width whose (bias-corrected) filter has the lowest train RMSE; the first on ties."""
    def rmse(j: int) -> float:
        b = fit_bias(filtered_train[j], z, bc) if bc else 0.0
        r = point_metrics(filtered_train[j] + b, z)["rmse_mm"]
        return np.inf if r is None else r
    return min(range(len(filtered_train)), key=rmse)


def sensor_baselines(train: Split, test: Split, sigmas=GF_SIGMAS_PX, cup_diameter: float = CUP_DIAMETER_M,
                     with_pred: bool = False) -> dict[str, dict]:
    """Metrics (mm, model.metrics.point_metrics) on the test split of every sensor baseline, each row
    with its fitted parameters (chosen on the train split only) and `train_rmse_mm` (to choose the best
    baseline without reading test). With `with_pred`, each row also holds `pred`: its predictions at the
    test points (m, NaN where it has none, aligned with test.z) for bootstrap intervals (model.stats).

    Rows: sls_raw; sls_bc, sls_bc_median; sls_gf, sls_gf_bc, sls_gf_bc_median (each its own width, with
    `sigma_px`, `sigma_grid_px` and `at_grid_edge`); const_mean; sls_image_median(_bc); and, when both
    splits carry fx, sls_cup_min, sls_cup_p10, sls_cup_median, each also with _bc (mean bias). Where both splits
    carry masked depths, each sls_ row again on them as sls_..._masked, and prior_cup_min(_bc), prior_cup_world(_bc) and prior_cup_cross(_bc)
    (the module's doc)."""
    rows = _sensor_rows(train, test, sigmas, cup_diameter, with_pred)
    if train.masked is not None and test.masked is not None:
        mtr, mte = replace(train, depths=train.masked, masked=None), replace(test, depths=test.masked, masked=None)
        for k, row in _sensor_rows(mtr, mte, sigmas, cup_diameter, with_pred).items():
            if k.startswith("sls_"):
                rows[f"{k}_masked"] = {**row, "plausibility": "masked"}
        if mtr.fx is not None and mte.fx is not None:
            rows.update(_prior_rows(mtr, mte, cup_diameter, with_pred))
    return rows


def prior_at_points(split: Split, cup_diameter: float = CUP_DIAMETER_M, clip: float = 0.5) -> np.ndarray:
    """What an untrained `cup_min_residual` network predicts at each grasp pixel of `split` (its depths as given,
    masked for the fair row): the footprint minimum (model/prior.py) at g, the image's valid median where the
    disc is all holes, bounded to that median +- `clip` m (DEPTH_CLIP x the default depth_scale)."""
    out = np.full(len(split.depths), np.nan)
    for i, (depth, (u, v), f) in enumerate(zip(split.depths, split.g, split.fx)):
        ok = _valid(depth)
        if not ok.any():
            continue
        ref = float(np.median(depth[ok]))
        c, r = _pixel(u, v, depth.shape[1], depth.shape[0])
        p = float(footprint_min_np(depth, float(f), cup_diameter / 2)[r, c])
        out[i] = min(max(p, ref - clip), ref + clip) if np.isfinite(p) else ref
    return out


def world_prior_at_points(geometry, records: list[dict], depths: list[np.ndarray], cup_radius: float = CUP_DIAMETER_M / 2,
                          clip: float = 0.5, readings=("visible",)):
    """What an untrained `cup_world_residual` network predicts at each record's grasp pixel (its native frame,
    `depths` as given: the masked ones for the fair row): model/prior.py's base-frame footprint at g, the image's
    valid median where it has no reading, bounded to that median +- `clip` m as the network bounds it. `readings`
    ("visible" that, "cross" an untrained `cup_cross_residual`'s: world_crossings' mean, the visible point's reading
    where it has none): one array for one reading, a tuple for several."""
    import torch

    from model.geometry import frame_maps, record_poses
    from model.prior import WORLD_MARGIN, bins_extent, world_crossings, world_footprint

    poses = record_poses(sorted({r["root"] for r in records}))
    extent = bins_extent(geometry.bins.values(), WORLD_MARGIN)
    out = {k: np.full(len(records), np.nan) for k in readings}
    maps: dict = {}
    for i, (r, depth) in enumerate(zip(records, depths, strict=True)):
        ok = _valid(depth)
        if not ok.any():
            continue
        T = poses[(str(r["root"]), int(r["id"]))]
        key = (int(r["width"]), int(r["height"]), *(float(r["intrinsics"][k]) for k in ("fx", "fy", "ppx", "ppy")), T.tobytes())
        if key not in maps:
            maps = {key: frame_maps(geometry, {**r, "T_base_cam": T})}
        m = maps[key]
        ref = float(np.median(depth[ok]))
        d = torch.from_numpy(np.asarray(depth, np.float32))[None, None]
        args = (d, m["ray_x"][None, None], m["ray_y"][None, None], T, cup_radius, extent, torch.tensor([ref]))
        p = world_footprint(*args)
        if "cross" in readings:
            mean = world_crossings(*args)[1]
            cross = torch.where(torch.isfinite(mean), mean, p)
        c, row = _pixel(r["g_u"], r["g_v"], depth.shape[1], depth.shape[0])
        for k in readings:
            val = float((p if k == "visible" else cross)[0, 0, row, c])
            out[k][i] = min(max(val, ref - clip), ref + clip) if np.isfinite(val) else ref
    return out[readings[0]] if len(readings) == 1 else tuple(out[k] for k in readings)


def _prior_rows(train: Split, test: Split, cup_diameter: float, with_pred: bool) -> dict[str, dict]:
    priors = [("prior_cup_min", prior_at_points(train, cup_diameter), prior_at_points(test, cup_diameter))]
    if train.world is not None and test.world is not None:
        priors.append(("prior_cup_world", train.world, test.world))
    if train.cross is not None and test.cross is not None:
        priors.append(("prior_cup_cross", train.cross, test.cross))
    rows = {}
    for name, tr, te in priors:
        rows.update(_prior_pair(name, tr, te, train, test, cup_diameter, with_pred))
    return rows


def _prior_pair(prior: str, tr: np.ndarray, te: np.ndarray, train: Split, test: Split, cup_diameter: float,
                with_pred: bool) -> dict[str, dict]:
    """A prior's row alone and with a mean bias correction fitted on train."""
    rows = {}
    for name, bc in ((prior, None), (f"{prior}_bc", "mean")):
        b = fit_bias(tr, train.z, bc) if bc else 0.0
        row = {**point_metrics(te + b, test.z), "train_rmse_mm": point_metrics(tr + b, train.z)["rmse_mm"],
               "plausibility": "masked", "cup_diameter_mm": cup_diameter * 1000.0}
        if bc:
            row["bias_correction_mm"] = b * 1000.0
        if with_pred:
            row["pred"] = te + b
        rows[name] = row
    return rows


def _sensor_rows(train: Split, test: Split, sigmas, cup_diameter: float, with_pred: bool) -> dict[str, dict]:
    rows: dict[str, dict] = {}

    def add(name: str, tr: np.ndarray, te: np.ndarray, bc: str | None = None, **params) -> None:
        b = fit_bias(tr, train.z, bc) if bc else 0.0
        row = {**point_metrics(te + b, test.z), "train_rmse_mm": point_metrics(tr + b, train.z)["rmse_mm"], **params}
        if bc:
            row["bias_correction_mm"] = b * 1000.0
        if with_pred:
            row["pred"] = te + b
        rows[name] = row

    raw_tr, raw_te = at_points(train.depths, train.g), at_points(test.depths, test.g)
    add("sls_raw", raw_tr, raw_te)
    add("sls_bc", raw_tr, raw_te, "mean")
    add("sls_bc_median", raw_tr, raw_te, "median")

    # Each filtered baseline picks its own width on the train split (GF alone, after a mean BC, after a
    # median BC); an optimum at either end of the grid is flagged: the grid would not have held it.
    sigmas = tuple(float(s) for s in sigmas)
    gf_tr, gf_te = gaussian_at_points(train.depths, train.g, sigmas), gaussian_at_points(test.depths, test.g, sigmas)
    for name, bc in (("sls_gf", None), ("sls_gf_bc", "mean"), ("sls_gf_bc_median", "median")):
        j = _best_width(gf_tr, train.z, bc)
        add(name, gf_tr[j], gf_te[j], bc, sigma_px=sigmas[j], sigma_grid_px=[min(sigmas), max(sigmas)],
            at_grid_edge=len(sigmas) > 1 and j in (0, len(sigmas) - 1))

    mean_label = float(np.mean(train.z[np.isfinite(train.z)]))
    add("const_mean", np.full(len(train.z), mean_label), np.full(len(test.z), mean_label), value_mm=mean_label * 1000.0)

    med_tr, med_te = image_medians(train.depths), image_medians(test.depths)
    add("sls_image_median", med_tr, med_te, region="whole image")
    add("sls_image_median_bc", med_tr, med_te, "mean", region="whole image")

    if train.fx is not None and test.fx is not None:
        q = tuple(CUP_REDUCTIONS.values())
        cup_tr = cup_footprint_depths(train.depths, train.g, train.fx, cup_diameter, q)
        cup_te = cup_footprint_depths(test.depths, test.g, test.fx, cup_diameter, q)
        for j, suffix in enumerate(CUP_REDUCTIONS):
            add(f"sls_cup_{suffix}", cup_tr[j], cup_te[j], cup_diameter_mm=cup_diameter * 1000.0)
            add(f"sls_cup_{suffix}_bc", cup_tr[j], cup_te[j], "mean", cup_diameter_mm=cup_diameter * 1000.0)
    return rows


def validation_baseline(train: Split, val: Split, z_hat: np.ndarray, cup_diameter: float = CUP_DIAMETER_M) -> dict:
    """The bar a trained model must clear to be promoted (model.registry): every baseline of `sensor_baselines`
    (sensor rows plain and masked, the prior alone, the constant) fitted on `train`, the one with the lowest
    validation RMSE chosen, and the model's RMSE (`z_hat`, aligned with `val.z`) on the same validation pokes
    (those where that baseline has a reading). Keys as the registry's metrics: `val_baseline`,
    `val_baseline_rmse_mm`, `val_baseline_model_rmse_mm`, `val_baseline_n`; empty with no validation pokes."""
    if not len(val.z):
        return {}
    rows = sensor_baselines(train, val, cup_diameter=cup_diameter, with_pred=True)
    best, best_rmse, best_ok = None, np.inf, None
    z_hat = np.asarray(z_hat, np.float64)
    for key, row in rows.items():
        ok = np.isfinite(row["pred"]) & np.isfinite(z_hat) & np.isfinite(val.z)
        if not ok.any():
            continue
        r = point_metrics(row["pred"][ok], val.z[ok])["rmse_mm"]
        if r < best_rmse:
            best, best_rmse, best_ok = key, r, ok
    if best is None:
        return {}
    return {"val_baseline": best, "val_baseline_rmse_mm": best_rmse,
            "val_baseline_model_rmse_mm": point_metrics(z_hat[best_ok], val.z[best_ok])["rmse_mm"],
            "val_baseline_n": int(best_ok.sum())}
