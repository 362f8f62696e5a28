"""`meta/stats.json`: per-feature min, max, mean, std and count, accumulated while the export streams.

LeRobot's layout (compute_stats.py): numeric features per element; images per channel, shape (C, 1, 1),
RGB scaled to [0, 1], depth maps unscaled (metres here). Nulls and NaN (depth holes) are left out.
"""

from __future__ import annotations

import numpy as np


class RunningStats:
    """Exact min / max / mean / std over everything `add`ed, per element (or per channel for images)."""

    BATCH = 1024  # values of a numeric feature reduced at once (per-value numpy calls cost more than the sums)

    def __init__(self):
        self.n = self.sum = self.sumsq = self.min = self.max = None
        self._pending: list = []

    def add(self, x) -> None:
        """One value of a numeric feature (a scalar or an array), per element; NaN left out."""
        self._pending.append(x)
        if len(self._pending) >= self.BATCH:
            self.reduce()

    def reduce(self) -> None:
        if not self._pending:
            return
        x = np.asarray(self._pending, np.float64)
        self._pending = []
        ok = np.isfinite(x)
        self._merge(ok.sum(0), np.where(ok, x, 0).sum(0), np.where(ok, x * x, 0).sum(0),
                    np.where(ok, x, np.inf).min(0), np.where(ok, x, -np.inf).max(0))

    def add_rgb(self, rgb: np.ndarray) -> None:
        """An H x W x 3 uint8 image, per channel, exactly, from each channel's histogram (fast at 640 x 480)."""
        levels = np.arange(256, dtype=np.float64)
        hists = [np.bincount(rgb[..., c].ravel(), minlength=256) for c in range(3)]
        nz = [np.flatnonzero(h) for h in hists]
        # Sums of products, not `@`: BLAS's threads cost milliseconds per call on a busy host.
        self._merge(np.array([h.sum() for h in hists]), np.array([(h * levels).sum() for h in hists]),
                    np.array([(h * levels * levels).sum() for h in hists]), np.array([z[0] for z in nz], float),
                    np.array([z[-1] for z in nz], float))

    def add_depth(self, depth: np.ndarray) -> None:
        """An H x W depth map, as one channel; holes (NaN, 0) left out."""
        d = depth[np.isfinite(depth) & (depth > 0)].astype(np.float64)
        if d.size:
            self._merge(np.array([d.size]), np.array([d.sum()]), np.array([(d * d).sum()]), np.array([d.min()]), np.array([d.max()]))

    def _merge(self, n, s, ss, lo, hi) -> None:
        if self.n is None:
            self.n, self.sum, self.sumsq, self.min, self.max = n, s, ss, lo, hi
            return
        self.n, self.sum, self.sumsq = self.n + n, self.sum + s, self.sumsq + ss
        self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)

    def to_dict(self, scale: float = 1.0, image: bool = False) -> dict:
        self.reduce()
        n = np.maximum(self.n, 1)
        mean = self.sum / n
        std = np.sqrt(np.maximum(self.sumsq / n - mean * mean, 0))
        shape = (-1, 1, 1) if image else np.shape(mean) or (1,)

        def out(v):
            v = np.where(self.n > 0, v, np.nan) / scale
            return np.reshape(v, shape).tolist()

        return {"min": out(self.min), "max": out(self.max), "mean": out(mean), "std": out(std),
                "count": [int(np.max(self.n))]}
