"""Grasp policies: where to poke next. Small and replaceable: a policy sees the frame, the pick bin and the
promoted model's prediction for the frame (if any), and returns the commanded pixel plus the base-frame point
it deprojects to (by sensor depth: the approach, not the policy, decides how to use the model there)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from cell.depth_model import Prediction
from cell.safety import Box
from drivers.base import Frame
from kinematics import Intrinsics, transform_points


@dataclass(frozen=True)
class Grasp:
    pixel: tuple[float, float]  # commanded (u, v)
    target: np.ndarray  # the pixel deprojected to the base frame (sensor depth, or the floor for holes)
    from_sensor: bool  # False when the pixel was a hole and the floor plane stood in
    policy: str | None = None  # the policy kind that chose it (None: a person did, `cell poke`)


class Policy(Protocol):
    def choose(self, frame: Frame, bin_box: Box, T_base_cam: np.ndarray, prediction: Prediction | None = None) -> Grasp: ...


def deproject_pixels(uv: np.ndarray, depth_at: np.ndarray, camera: Intrinsics, T_base_cam: np.ndarray,
                     floor_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points for pixels: by sensor depth where valid, else where the ray meets the floor."""
    rays = transform_points(T_base_cam, camera.deproject(uv, np.ones(len(uv)))) - T_base_cam[:3, 3]
    valid = np.isfinite(depth_at) & (depth_at > 0)
    # A ray deprojected at depth 1 has optical-axis length 1, so scaling by depth gives the point.
    scale = np.where(valid, depth_at, (floor_z - T_base_cam[2, 3]) / np.where(rays[:, 2] == 0, -1e-9, rays[:, 2]))
    return T_base_cam[:3, 3] + rays * scale[:, None], valid


NO_BIN_PIXEL = "no pixel of the image deprojects into the pick bin: check camera.T_base_cam"


class RandomPolicy:
    """The paper's policy: uniformly random pixels whose deprojection lies in the pick bin, clear of walls."""

    name = "random"

    def __init__(self, wall_margin: float, seed: int = 0, tries: int = 256):
        self.margin, self.tries = wall_margin, tries
        self.rng = np.random.default_rng(seed)

    def _candidates(self, frame: Frame, bin_box: Box, T_base_cam: np.ndarray):
        cam = frame.intrinsics
        h, w = frame.depth.shape
        uv = self.rng.uniform([0, 0], [w - 1, h - 1], size=(self.tries, 2))
        d = frame.depth[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
        pts, valid = deproject_pixels(uv, d, cam, T_base_cam, float(bin_box.lo[2]))
        inside = bin_box.inside_xy(pts, self.margin)  # the bin's own axes: it may be turned about z
        return uv, pts, valid, inside

    def choose(self, frame: Frame, bin_box: Box, T_base_cam: np.ndarray, prediction: Prediction | None = None) -> Grasp:
        uv, pts, valid, inside = self._candidates(frame, bin_box, T_base_cam)
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            raise RuntimeError(NO_BIN_PIXEL)
        i = self._prefer(idx, pts, valid, bin_box)
        return Grasp((float(uv[i, 0]), float(uv[i, 1])), pts[i], bool(valid[i]), self.name)

    def _prefer(self, idx, pts, valid, bin_box) -> int:
        return int(idx[0])


class AboveFloorPolicy(RandomPolicy):
    """Favours pixels the sensor sees above the bin floor (on items), falling back to any bin pixel."""

    name = "above_floor"

    def __init__(self, wall_margin: float, floor_margin: float, seed: int = 0, tries: int = 256):
        super().__init__(wall_margin, seed, tries)
        self.floor_margin = floor_margin

    def _prefer(self, idx, pts, valid, bin_box) -> int:
        raised = idx[valid[idx] & (pts[idx, 2] > bin_box.lo[2] + self.floor_margin)]
        return int(raised[0] if raised.size else idx[0])


class UncertaintyPolicy(RandomPolicy):
    """Pokes where the model is unsure: a pixel of the pick bin (clear of walls, as RandomPolicy decides it)
    drawn with probability (1 - mix) / N + mix * (var + floor) / sum(var + floor) over the N bin pixels, so
    poking teaches the model most where it knows least. mix 0, or no prediction: the random policy itself."""

    name = "uncertainty"

    def __init__(self, wall_margin: float, mix: float, variance_floor: float, seed: int = 0, tries: int = 256):
        super().__init__(wall_margin, seed, tries)
        self.mix, self.floor = float(mix), float(variance_floor)
        self._rays: tuple[tuple, np.ndarray] | None = None  # (camera key, per-pixel rays in base of optical length 1)

    def _pixel_rays(self, frame: Frame, T_base_cam: np.ndarray) -> np.ndarray:
        key = (frame.depth.shape, frame.intrinsics, T_base_cam.tobytes())
        if self._rays is None or self._rays[0] != key:
            h, w = frame.depth.shape
            uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
            uv = np.stack([uu.ravel(), vv.ravel()], 1)
            cam = frame.intrinsics
            self._rays = (key, transform_points(T_base_cam, cam.deproject(uv, np.ones(len(uv)))) - T_base_cam[:3, 3])
        return self._rays[1]

    def choose(self, frame: Frame, bin_box: Box, T_base_cam: np.ndarray, prediction: Prediction | None = None) -> Grasp:
        if prediction is None or self.mix == 0.0:
            return replace(super().choose(frame, bin_box, T_base_cam), policy=RandomPolicy.name)  # the paper's policy itself
        h, w = frame.depth.shape
        d = frame.depth.ravel()
        rays, origin = self._pixel_rays(frame, T_base_cam), T_base_cam[:3, 3]
        valid = np.isfinite(d) & (d > 0)
        # Where each pixel's ray ends: at the sensor's depth, or on the floor for holes (as deproject_pixels).
        to_floor = (float(bin_box.lo[2]) - origin[2]) / np.where(rays[:, 2] == 0, -1e-9, rays[:, 2])
        pts = origin + rays * np.where(valid, d, to_floor)[:, None]
        idx = np.flatnonzero(bin_box.inside_xy(pts, self.margin))
        if idx.size == 0:
            raise RuntimeError(NO_BIN_PIXEL)
        var = np.asarray(prediction.var, float).ravel()[idx]
        known = np.isfinite(var)  # a pixel the model gives no finite variance for is as unsure as its most unsure one
        var = np.where(known, np.maximum(var, 0.0), np.max(var[known], initial=0.0)) + self.floor
        p = (1.0 - self.mix) / idx.size + self.mix * var / var.sum()
        i = int(self.rng.choice(idx, p=p / p.sum()))
        return Grasp((float(i % w), float(i // w)), pts[i], bool(valid[i]), self.name)  # the pixel's centre


def make_policy(policy_cfg) -> Policy:
    if policy_cfg.kind == "uncertainty":
        return UncertaintyPolicy(policy_cfg.wall_margin, policy_cfg.uncertainty_mix, policy_cfg.variance_floor,
                                 policy_cfg.seed)
    if policy_cfg.kind == "above_floor":
        return AboveFloorPolicy(policy_cfg.wall_margin, policy_cfg.floor_margin, policy_cfg.seed)
    return RandomPolicy(policy_cfg.wall_margin, policy_cfg.seed)


class EmptyBinDetector:
    """Says a bin is empty when a depth map shows (almost) nothing above its floor inside its walls: the
    sensor's by default, or the model's z-hat, which sees the transparent and mirrored items the sensor misses."""

    def __init__(self, tolerance: float, wall_margin: float, max_fraction: float = 0.01):
        self.tol, self.margin, self.max_fraction = tolerance, wall_margin, max_fraction
        self._masks: dict[tuple, np.ndarray] = {}

    def _mask(self, frame: Frame, bin_box: Box, T_base_cam: np.ndarray) -> np.ndarray:
        """Pixels whose ray meets the floor inside the bin (cached per bin and camera)."""
        key = (tuple(bin_box.lo), tuple(bin_box.hi), bin_box.yaw, frame.depth.shape, T_base_cam.tobytes(), frame.intrinsics)
        if key not in self._masks:
            cam = frame.intrinsics
            h, w = frame.depth.shape
            uu, vv = np.meshgrid(np.arange(w), np.arange(h))
            uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
            pts, _ = deproject_pixels(uv, np.full(len(uv), np.nan), cam, T_base_cam, float(bin_box.lo[2]))
            self._masks[key] = bin_box.inside_xy(pts, self.margin).reshape(h, w)
        return self._masks[key]

    def raised_fraction(self, depth: np.ndarray, frame: Frame, bin_box: Box, T_base_cam: np.ndarray) -> float:
        """The share of the bin's floor pixels whose `depth` (camera-frame z, m; the frame's shape) lies more
        than the tolerance above the floor; holes do not count."""
        mask = self._mask(frame, bin_box, T_base_cam)
        vv, uu = np.nonzero(mask)
        d = np.asarray(depth)[vv, uu]
        ok = np.isfinite(d) & (d > 0)
        if not ok.any():
            return 0.0
        cam = frame.intrinsics
        pts, _ = deproject_pixels(np.stack([uu[ok], vv[ok]], 1).astype(float), d[ok], cam, T_base_cam, 0.0)
        return float(np.mean(pts[:, 2] > bin_box.lo[2] + self.tol))

    def is_empty(self, frame: Frame, bin_box: Box, T_base_cam: np.ndarray, depth: np.ndarray | None = None) -> bool:
        """By `depth` (default: the sensor's, `frame.depth`)."""
        depth = frame.depth if depth is None else depth
        return self.raised_fraction(depth, frame, bin_box, T_base_cam) < self.max_fraction
