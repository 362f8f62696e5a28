"""Point metrics at the test grasp pixels, and predictions there, for training reports and evaluation."""

from __future__ import annotations

import numpy as np
import torch

from model.losses import gather_at


def point_metrics(pred: np.ndarray, z: np.ndarray) -> dict:
    """RMSE, MAE and bias (prediction - label) in millimetres over the finite pairs, and their count."""
    pred, z = np.asarray(pred, np.float64), np.asarray(z, np.float64)
    ok = np.isfinite(pred) & np.isfinite(z)
    if not ok.any():
        return {"rmse_mm": None, "mae_mm": None, "bias_mm": None, "n": 0}
    e = (pred[ok] - z[ok]) * 1000.0
    return {"rmse_mm": float(np.sqrt(np.mean(e**2))), "mae_mm": float(np.mean(np.abs(e))),
            "bias_mm": float(np.mean(e)), "n": int(ok.sum())}


def discard_curve(pred, z, var, fractions=(0.0, 0.1, 0.2, 0.3, 0.5)) -> dict[float, float]:
    """RMSE (mm) after removing the given fraction of points with the highest predicted variance."""
    pred, z, var = (np.asarray(a, np.float64) for a in (pred, z, var))
    order = np.argsort(var, kind="stable")
    e2 = ((pred - z)[order] * 1000.0) ** 2
    n = len(e2)
    return {f: float(np.sqrt(e2[: max(1, int(round(n * (1 - f))))].mean())) for f in fractions}


def coverage(pred, z, var, k: float = 2.0) -> float | None:
    """The fraction of finite points whose error lies within +-k predicted standard deviations (a calibrated
    Gaussian V_hat covers 95.4 % at k = 2)."""
    pred, z, var = (np.asarray(a, np.float64) for a in (pred, z, var))
    ok = np.isfinite(pred) & np.isfinite(z) & np.isfinite(var)
    if not ok.any():
        return None
    return float(np.mean(np.abs(pred[ok] - z[ok]) <= k * np.sqrt(np.maximum(var[ok], 0.0))))


@torch.no_grad()
def predict_points(net: torch.nn.Module, batches, device) -> dict[str, np.ndarray]:
    """Run `net` (eval mode) over batches (dicts from `model.data`) and read Z_hat, V_hat at each `g`.
    Returns numpy arrays: z_hat, v_hat, z, y, sensor, gt, index."""
    was = net.training
    net.eval()
    out = {k: [] for k in ("z_hat", "v_hat", "z", "y", "sensor", "gt", "index")}
    try:
        for b in batches:
            zh, vh = net(b["rgb"].to(device, non_blocking=True), b["depth"].to(device, non_blocking=True))
            g = b["g"].to(device)
            out["z_hat"].append(gather_at(zh, g)[:, 0].cpu())
            out["v_hat"].append(gather_at(vh, g)[:, 0].cpu())
            for k in ("z", "y", "sensor", "gt", "index"):
                out[k].append(b[k].cpu())
    finally:
        net.train(was)
    return {k: (torch.cat(v).double().numpy() if v else np.zeros(0)) for k, v in out.items()}


def summarise(points: dict[str, np.ndarray]) -> dict:
    """The metrics a training run reports: model and raw sensor on the same test picks."""
    m = point_metrics(points["z_hat"], points["z"])
    s = point_metrics(points["sensor"], points["z"])
    out = {"test_rmse_mm": m["rmse_mm"], "test_mae_mm": m["mae_mm"], "test_bias_mm": m["bias_mm"],
           "test_n": m["n"], "sensor_rmse_mm": s["rmse_mm"], "sensor_mae_mm": s["mae_mm"],
           "sensor_bias_mm": s["bias_mm"], "sensor_n": s["n"]}
    if m["n"] and s["n"] and s["n"] < m["n"]:  # the sensor had no reading near some picks
        ok = np.isfinite(points["sensor"])
        out["test_rmse_mm_where_sensor"] = point_metrics(points["z_hat"][ok], points["z"][ok])["rmse_mm"]
    if m["n"] >= 5:
        curve = discard_curve(points["z_hat"], points["z"], points["v_hat"])
        out["test_rmse_mm_discard20"] = curve[0.2]
        out["test_discard20_gain"] = 1.0 - curve[0.2] / curve[0.0] if curve[0.0] > 0 else None  # > 0: V_hat ranks errors
        out["test_cover2"] = coverage(points["z_hat"], points["z"], points["v_hat"])
    if np.isfinite(points["gt"]).any():
        out["test_gt_rmse_mm"] = point_metrics(points["z_hat"], points["gt"])["rmse_mm"]
    return out
