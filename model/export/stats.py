"""`meta/stats.json`: per-feature min, max, mean, std and count, accumulated while the export streams.

LeRobot's layout (compute_stats.py): numeric features per element; images per channel, shape (C, 1, 1),
RGB scaled to [0, 1], depth maps unscaled (metres here). Nulls and NaN (depth holes) are left out.
"""

from __future__ import annotations

import numpy as np


class RunningStats:
    """Exact min / max / mean / std over everything `add`ed, per element (or per channel for images)."""

    def __init__(self):
        self.n = self.sum = self.sumsq = self.min = self.max = None

    def add(self, x: np.ndarray, axis=None) -> None:
        """`x`: one value (any shape); for images (H, W, C) give axis=(0, 1) to reduce to channels."""
        x = np.asarray(x, np.float64)
        ok = np.isfinite(x)
        if axis is not None:
            n, s, ss = ok.sum(axis), np.where(ok, x, 0).sum(axis), np.where(ok, x * x, 0).sum(axis)
            lo, hi = np.where(ok, x, np.inf).min(axis), np.where(ok, x, -np.inf).max(axis)
        else:
            n, s, ss = ok.astype(np.int64), np.where(ok, x, 0), np.where(ok, x * x, 0)
            lo, hi = np.where(ok, x, np.inf), np.where(ok, x, -np.inf)
        if self.n is None:
            self.n, self.sum, self.sumsq, self.min, self.max = n, s, ss, lo, hi
            return
        self.n, self.sum, self.sumsq = self.n + n, self.sum + s, self.sumsq + ss
        self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)

    def to_dict(self, scale: float = 1.0, image: bool = False) -> dict:
        n = np.maximum(self.n, 1)
        mean = self.sum / n
        std = np.sqrt(np.maximum(self.sumsq / n - mean * mean, 0))
        shape = (-1, 1, 1) if image else np.shape(mean) or (1,)

        def out(v):
            v = np.where(self.n > 0, v, np.nan) / scale
            return np.reshape(v, shape).tolist()

        return {"min": out(self.min), "max": out(self.max), "mean": out(mean), "std": out(std),
                "count": [int(np.max(self.n))]}
