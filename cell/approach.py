"""The depth-guided approach's plan: for the commanded pixel, fast to a stand-off over the predicted contact and then
the probe, where the prediction is to be trusted, or else the slow descent from travel height, with the reason.

The pick loop (`cell.loop.PickLoop._poke`) acts on the plan and stores it with the record as poke.extra["approach"],
so that reaching a surface early or late is auditable; the settings are `descent.approach` (cell.config).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cell.depth_model import Prediction
from cell.policy import Grasp, deproject_pixels
from drivers.base import Frame

MIRROR_TOLERANCE = 0.01  # m: sensor depth this far below the bin floor is a reflection (a mirror), not a surface
# m: a fast part shorter than this gains nothing over the slow descent (at 0.25 m/s and a 1 m/s^2 ramp, 2 cm take
# 0.28 s against 0.4 s at 0.05 m/s)
MIN_FAST_TRAVEL = 0.02


@dataclass
class Approach:
    """How a poke goes down (`plan_approach`), and what it acted on: stored with the record as
    poke.extra["approach"] so that reaching a surface early or late is auditable."""

    guided: bool  # fast to the stand-off, then the probe; False: the slow descent from travel height
    fallback: str | None  # why not guided: disabled, no_frame, wall, no_model, hole, mirror, bad_prediction, sigma, disagreement, no_gain
    source: str | None  # whose depth: "model" (the promoted model's z-hat) or "sensor" (with descent.approach.sensor_sigma)
    model: str | None  # the model's registry version
    z_hat_cam: float | None  # the depth acted on at the commanded pixel (m, camera frame)
    sigma: float | None  # its sigma (m)
    standoff_z: float | None  # where the fast part ends (m, base frame), guided only
    fast_travel: float = 0.0  # m the fast part went down
    overshoot: bool = False  # the fast part ended in contact: the surface was above the stand-off
    contact_speed: float = 0.0  # m/s the cup met the surface at (commanded)
    xy: tuple[float, float] | None = None  # guided: where the arm goes down (base m), the ray at z-hat

    def record(self) -> dict[str, Any]:
        """A JSON-able dict (a model's NaN is stored as None)."""
        return {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in asdict(self).items()}


def plan_approach(frame: Frame, grasp: Grasp, pred: Prediction | None, descent, b, T_base_cam: np.ndarray,
                  travel_z: float, cup_diameter: float) -> Approach:
    """The plan at `grasp`'s pixel in pick bin `b` (cell.safety's bin limits) under `descent` (the config's descent
    section). The prediction is the promoted model's (z-hat, sigma) there, or without one the sensor's depth with
    descent.approach.sensor_sigma: a hole, or a mirror's reading from below the floor, gives no shortcut."""
    a = descent.approach
    u, v = grasp.pixel
    h, w = frame.depth.shape
    d = float(frame.depth[int(np.clip(round(v), 0, h - 1)), int(np.clip(round(u), 0, w - 1))])
    cam = frame.intrinsics

    def point(z_cam: float) -> np.ndarray:  # the base-frame point of the pixel's ray at camera depth z_cam
        pts, _ = deproject_pixels(np.array([[u, v]], float), np.array([z_cam]), cam, T_base_cam, float(b.lo[2]))
        return pts[0]

    def height(z_cam: float) -> float:
        return float(point(z_cam)[2])

    sensed = bool(np.isfinite(d) and d > 0)
    trusted = sensed and height(d) >= b.lo[2] - MIRROR_TOLERANCE
    if pred is not None:
        (z_hat, sigma), source = pred.at(u, v), "model"
    else:
        z_hat, sigma, source = (d, a.sensor_sigma, "sensor") if trusted else (None, None, "sensor")
    plan = Approach(False, None, source, pred.model if pred is not None else None, z_hat, sigma, None,
                    contact_speed=float(descent.speed))
    rim = cup_diameter / 2
    if not a.guided:
        plan.fallback = "disabled"
    elif wall_gap(b, grasp.target, rim) < a.wall_clearance:
        plan.fallback = "wall"  # the cup at the target itself could catch a wall, whatever is predicted
    elif pred is None and not a.sensor_guided:
        plan.fallback = "no_model"  # descent.approach.sensor_guided is off: the slow descent until a model is promoted
    elif z_hat is None:
        plan.fallback = "mirror" if sensed else "hole"
    elif not (np.isfinite(z_hat) and np.isfinite(sigma) and z_hat > 0):
        plan.fallback = "bad_prediction"
    elif sigma > a.max_sigma:
        plan.fallback = "sigma"
    elif source == "model" and trusted and abs(z_hat - d) > a.max_disagreement:
        plan.fallback = "disagreement"  # a sensor hole (or mirror) is no check: the model alone decides there
    else:
        # The arm goes down where the ray meets the predicted surface, not where it meets the sensor's (on a
        # glass the sensor's point lies on the floor, centimetres away along an oblique ray). The camera looks
        # down, so a nearer depth is a higher point: z-hat - k sigma is as high as the contact is likely to be
        # (k sigmas), and the margin on top leaves the fast part room to brake. The cup stops on the first point
        # its rim touches: the sensor's highest reading under the cup and its margin counts too, not the pixel's
        # alone (at an item's edge the pixel may see the floor beside it). Never above travel height, nor under
        # the floor plus the margin: nothing lies under the floor.
        at = point(z_hat)
        plan.xy = (float(at[0]), float(at[1]))
        top = highest_under_cup(frame, at[:2], height(z_hat - a.k * sigma), b, travel_z, T_base_cam, a, cup_diameter,
                                pred is None)
        plan.standoff_z = float(max(min(top + a.margin, travel_z), b.lo[2] + a.margin))
        if travel_z - plan.standoff_z < MIN_FAST_TRAVEL:
            plan.fallback = "no_gain"  # a surface just under travel height: the ramps would eat the gain
        elif wall_gap(b, at, rim) < a.wall_clearance:
            plan.fallback = "wall"  # the cup where the arm goes down (the ray at z-hat) could catch a wall
        else:
            plan.guided = True
    return plan


def wall_gap(b, xy, cup_radius: float) -> float:
    """m between the rim of the cup centred at base `xy` and the nearest inner wall face of bin `b` (cell.safety's
    Box, turned or not); negative where the rim overlaps a wall. The fast part and the probe after it go straight
    down at one xy (cell.loop.PickLoop._poke: over it at travel height, above every rim, then down), so the cup's
    disc there is its disc all the way down: clear of each face it is clear of the walls, corners included. The
    tool above the cup is no wider than the cup as far as the config knows, and the flange stays over the rims
    (cell.preflight.check_config)."""
    return float(np.min(b.half_xy - np.abs(b.local_xy(np.asarray(xy, float))[0]))) - cup_radius


def highest_under_cup(frame: Frame, xy, at_pixel: float, b, travel_z: float, T_base_cam: np.ndarray, a,
                      cup_diameter: float, sensor_only: bool) -> float:
    """The highest base z the cup may meet going straight down at base `xy`, never under `at_pixel` (the height of
    z-hat - k sigma on the pixel's ray): also every sensor reading (holes skipped) whose point lies within the cup's
    radius, widened by descent.approach.footprint_margin and a pixel at its depth (for rounding), of `xy`, less k
    sensor_sigma along its ray where the sensor alone guides. The cup stops on the first point its rim touches, the
    arm's xy is only as good as the calibration, and at an item's edge the model, like the pixel, may see the floor
    beside it: a reading of the item bounds the stand-off wherever the sensor sees it. The test is in the base frame,
    over the image of the whole cylinder the cup sweeps from travel height to the floor: seen obliquely (towards a
    bin's outer walls) an item's top shows further from the image centre than the floor under the same xy, outside
    a disc about the pixel. The walls of bin `b` are known: their readings (beyond the inner faces less half of
    descent.approach.wall_clearance, the faces' own included) bound nothing, for the cup keeps wall_clearance from
    them (`wall_gap`). `a` is descent.approach."""
    cam, depth, floor_z = frame.intrinsics, frame.depth, float(b.lo[2])
    h, w = depth.shape
    reach = cup_diameter / 2 + a.footprint_margin
    ring = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    rim = np.column_stack([xy[0] + reach * np.cos(ring), xy[1] + reach * np.sin(ring)])
    sweep = np.vstack([np.column_stack([rim, np.full(len(ring), z)]) for z in (travel_z, floor_z)])
    T_cam_base = np.linalg.inv(T_base_cam)
    with np.errstate(invalid="ignore", divide="ignore"):
        uv = cam.project(sweep @ T_cam_base[:3, :3].T + T_cam_base[:3, 3])
    if not np.isfinite(uv).all():
        return at_pixel
    (c0, r0), (c1, r1) = np.floor(uv.min(axis=0)).astype(int) - 1, np.ceil(uv.max(axis=0)).astype(int) + 1
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w - 1), min(r1, h - 1)
    if c0 > c1 or r0 > r1:
        return at_pixel
    vv, uu = np.mgrid[r0:r1 + 1, c0:c1 + 1]
    d = depth[r0:r1 + 1, c0:c1 + 1].astype(np.float64).ravel()
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return at_pixel
    d, pix = d[ok], np.column_stack([uu.ravel()[ok], vv.ravel()[ok]]).astype(float)
    pts, _ = deproject_pixels(pix, d, cam, T_base_cam, floor_z)
    under = (np.hypot(pts[:, 0] - xy[0], pts[:, 1] - xy[1]) <= reach + d / cam.fx) & b.inside_xy(pts, a.wall_clearance / 2)
    if not under.any():
        return at_pixel
    if sensor_only:  # k sensor sigmas nearer along each reading's ray (where it is decides what it is, above)
        pts = deproject_pixels(pix[under], d[under] - a.k * a.sensor_sigma, cam, T_base_cam, floor_z)[0]
        return float(max(at_pixel, pts[:, 2].max()))
    return float(max(at_pixel, pts[under, 2].max()))
