"""The suction cup's footprint in the image: where the tooltip stops is set by the first point its rim touches,
so a reading of depth at one pixel is not where the cup stops; the nearest surface under its disc is. Used by
the sensor baselines (model.baselines); the depth-guided approach tests the readings' points in the base frame
instead (cell.approach.highest_under_cup: an oblique view shows a tall item's top outside the pixel's disc)."""

from __future__ import annotations

import numpy as np

CUP_DIAMETER_M = 0.034  # the default of gripper.cup_diameter; callers pass the cell's own


def cup_radius_px(fx: float, z: float, cup_diameter: float = CUP_DIAMETER_M) -> float:
    """The cup's radius in pixels at depth z (pinhole: f * (d / 2) / z)."""
    return float(fx) * (cup_diameter / 2.0) / float(z)


def footprint_values(depth: np.ndarray, u: float, v: float, radius_px: float) -> np.ndarray:
    """The valid (finite, > 0) values of `depth` whose pixel centres lie within `radius_px` of (u, v) (a closed disc)."""
    h, w = depth.shape
    c0, c1 = max(int(np.floor(u - radius_px)), 0), min(int(np.ceil(u + radius_px)), w - 1)
    r0, r1 = max(int(np.floor(v - radius_px)), 0), min(int(np.ceil(v + radius_px)), h - 1)
    if c0 > c1 or r0 > r1:
        return np.zeros(0)
    win = depth[r0:r1 + 1, c0:c1 + 1]
    yy, xx = np.mgrid[r0:r1 + 1, c0:c1 + 1]
    inside = ((xx - u) ** 2 + (yy - v) ** 2 <= radius_px**2) & np.isfinite(win) & (win > 0)
    return win[inside].astype(np.float64)
