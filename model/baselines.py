"""Structured-light sensor baselines at the grasp points, as the paper's Table I: raw, BC (a constant
bias fitted on the train split), GF (a hole-aware Gaussian filter, width chosen on the train split) and
GF/BC. Everything works on sensor depth maps and grasp pixels; no torch."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from model.data import sensor_at
from model.metrics import point_metrics

GF_SIGMAS_PX = (0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0)


def gaussian_filter_depth(depth: np.ndarray, sigma_px: float) -> np.ndarray:
    """Normalised convolution: blur(depth * valid) / blur(valid), so holes neither pull the result to
    zero nor spread NaN; pixels with no valid neighbours within reach stay NaN."""
    valid = (np.isfinite(depth) & (depth > 0)).astype(np.float32)
    d0 = np.where(valid > 0, depth, 0.0).astype(np.float32)
    k = int(2 * np.ceil(3 * sigma_px) + 1)
    num = cv2.GaussianBlur(d0, (k, k), sigma_px, borderType=cv2.BORDER_REFLECT)
    den = cv2.GaussianBlur(valid, (k, k), sigma_px, borderType=cv2.BORDER_REFLECT)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-6), np.nan).astype(np.float32)


def at_points(depths: list[np.ndarray], g: np.ndarray) -> np.ndarray:
    """Sensor value at each grasp pixel (nearest valid ring, see model.data.sensor_at)."""
    return np.array([sensor_at(d, u, v) for d, (u, v) in zip(depths, g)], np.float64)


def fit_bias(pred: np.ndarray, z: np.ndarray) -> float:
    """The constant that, added to the prediction, minimises squared error on these points."""
    ok = np.isfinite(pred) & np.isfinite(z)
    return float(np.mean(z[ok] - pred[ok])) if ok.any() else 0.0


@dataclass
class Split:
    depths: list[np.ndarray]  # sensor depth maps (metres, NaN holes), one per poke
    g: np.ndarray  # (N, 2) grasp pixels
    z: np.ndarray  # (N,) labels: contact depth along the optical axis (m)


def sensor_baselines(train: Split, test: Split, sigmas=GF_SIGMAS_PX) -> dict[str, dict]:
    """Metrics (mm) on the test split for sls_raw, sls_bc, sls_gf, sls_gf_bc; GF's width and BC's bias
    are chosen on the train split only."""
    raw_tr, raw_te = at_points(train.depths, train.g), at_points(test.depths, test.g)
    bias = fit_bias(raw_tr, train.z)
    out = {"sls_raw": point_metrics(raw_te, test.z),
           "sls_bc": {**point_metrics(raw_te + bias, test.z), "bias_correction_mm": bias * 1000}}
    # Each filtered baseline picks its own best width on the train split (GF alone, and GF after BC).
    filtered = {s: at_points([gaussian_filter_depth(d, s) for d in train.depths], train.g) for s in sigmas}
    s_gf = min(sigmas, key=lambda s: _rmse(filtered[s], train.z))
    s_bc = min(sigmas, key=lambda s: _rmse(filtered[s] + fit_bias(filtered[s], train.z), train.z))
    for key, s, bc in (("sls_gf", s_gf, False), ("sls_gf_bc", s_bc, True)):
        te = at_points([gaussian_filter_depth(d, s) for d in test.depths], test.g)
        b = fit_bias(filtered[s], train.z) if bc else 0.0
        out[key] = {**point_metrics(te + b, test.z), "sigma_px": s}
        if bc:
            out[key]["bias_correction_mm"] = b * 1000
    return out


def _rmse(pred: np.ndarray, z: np.ndarray) -> float:
    r = point_metrics(pred, z)["rmse_mm"]
    return np.inf if r is None else r
