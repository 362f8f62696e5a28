"""A structured-light depth sensor model, ray cast through the MuJoCo bin world.

A projector beside the camera throws a pattern; the camera finds it and triangulates. What that gets
wrong is what this module reproduces, each from the geometry of the scene rather than as a label:

- axial noise: matching is good to a fraction of a pixel of disparity d = f b / z, so depth noise is
  sigma_z = z^2 sigma_d / (f b) (the k z^2 law), worse at grazing incidence and on shiny surfaces, and
  spatially correlated over the matching window; disparity is quantised to `subpixel` steps;
- dropouts at depth edges (matching windows straddling a jump fail their consistency check);
- projector shadows: a surface the projector cannot see has no pattern on it, so no depth;
- transparent items: the pattern passes through, so the sensor reports what lies behind, or a weak
  noisy return from the surface itself, or nothing;
- mirrors: the camera sees the pattern by reflection, so the depth is the length of the reflected path
  (camera -> mirror -> whatever the mirror shows, up to the ceiling: errors of metres), or nothing;
- shiny items: glare holes where the surface reflects the projector straight into the camera
  (specular angle), extra noise, and patches that behave like a mirror (inter-reflections).

Parameters come from the config's `camera.sensor` section: `SensorParams` (sim_drivers/config.py, the
schema, re-exported here) lists every one with its default and meaning (defaults: a RealSense D415-like
sensor at its native 1280x720 resolution).

What the defaults must give over bin piles at ~0.85 m (valid returns against the true surface; holes apart):
the ranges tests/sim_drivers/test_sim_sensor.py holds them to. Typical values (`python bench/sim.py --rmse`) are in
docs/measurements.md.

    class        RMSE range     holes range
    diffuse      < 5 mm         < 15 %
    shiny        5 - 80 mm      2 - 35 %
    transparent  30 - 250 mm    20 - 65 %
    mirror       0.3 - 5 m      15 - 65 %
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from kinematics.arm_view import ARM_SEGMENTATION_ID
from sim_drivers.config import SensorParams  # noqa: F401 (the schema, re-exported for the model's users)
from sim_drivers.raycast import camera_rays, ray_capsules
from sim_drivers.scene import OPAQUE, REFLECTED, SCENE
from sim_drivers.world import BinWorld

DIFFUSE, SHINY, TRANSPARENT, MIRROR = 0, 1, 2, 3
ARM_GEOM = -2  # Trace.geom of a pixel that sees the arm (its proxies are not MuJoCo geoms); -1 is a miss
BOARD_GEOM = -3  # Trace.geom of a pixel that sees a calibration board (BoardPlane)
BOARD_BACK = 0.55  # grey level of a board's unprinted back
BOARD_SUPERSAMPLE = 4  # rays per pixel side on the board: anti-aliased edges, so corners land to sub-pixel


@dataclass
class BoardPlane:
    """A flat printed board (a calibration target) in the scene: `texture` (H x W grey, uint8 or 0..1; column
    = board x, row = board y) covers `size` (m, x by y) from the board frame's origin in its xy plane, the
    printed face looking along the board's -z (OpenCV's ChArUco frame). It has no thickness and no physics
    (the MuJoCo world knows nothing of it); rays meet it before whatever lies behind it."""

    T_base_board: np.ndarray
    size: tuple[float, float]
    texture: np.ndarray

    def grey(self, local_xy: np.ndarray) -> np.ndarray:
        """Texture grey (0..1) at board-frame points (N, 2), nearest texel, clamped to the board."""
        tex = self.texture
        h, w = tex.shape[:2]
        col = np.clip((local_xy[:, 0] / self.size[0] * w).astype(int), 0, w - 1)
        row = np.clip((local_xy[:, 1] / self.size[1] * h).astype(int), 0, h - 1)
        g = tex[row, col].astype(float)
        return g / 255.0 if tex.dtype == np.uint8 else g

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays from `origin` (3,) along `dirs` (N, 3) against the board: (distance in units of |dir|, inf on a
        miss; board-frame xy of the hit (N, 2); whether the ray meets the printed face)."""
        R, t = self.T_base_board[:3, :3], self.T_base_board[:3, 3]
        n = R[:, 2]
        dn = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((t - origin) @ n) / dn
        local = (origin - t) @ R[:, :2] + s[:, None] * (dirs @ R[:, :2])
        inside = (s > 0) & np.all((local >= 0) & (local <= self.size), axis=1)
        return np.where(inside, s, np.inf), local, dn > 0


# ------------------------------------------------------------------------------------------- tracing
@dataclass
class Trace:
    """Everything ray casting found for one image: primary hits, what lies behind transparent
    pixels, and the far end of rays reflected off mirror and shiny pixels (flattened row-major)."""

    height: int
    width: int
    origin: np.ndarray  # camera centre (base)
    dirs: np.ndarray  # (N, 3) unit rays (base)
    zfac: np.ndarray  # (N,) cosine of each ray to the optical axis
    dist: np.ndarray  # (N,) distance to the first surface (inf: none)
    geom: np.ndarray  # (N,) its geom id (-1: none)
    normal: np.ndarray  # (N, 3) its unit normal, facing the camera
    item: np.ndarray  # (N,) item index (-1: bins, table)
    optical: np.ndarray  # (N,) optical class code
    behind_idx: np.ndarray  # pixels on transparent surfaces...
    behind: tuple  # ...and (dist, geom, normal) of the first opaque surface along their rays
    refl_idx: np.ndarray  # mirror and shiny pixels...
    refl_dir: np.ndarray  # ...their reflected directions...
    refl: tuple  # ...and (dist from the mirror, geom, normal) of what the reflected ray meets
    arm: tuple = ()  # the arm's capsules (a, b, radius) in base, drawn over the scene (geom ARM_GEOM)
    board: tuple | None = None  # (pixel indices, grey 0..1) of the pixels that see a calibration board

    @property
    def points(self) -> np.ndarray:
        return self.origin + self.dirs * np.where(np.isfinite(self.dist), self.dist, 0.0)[:, None]

    def true_depth(self) -> np.ndarray:
        z = (self.dist * self.zfac).astype(np.float32)
        z[~np.isfinite(z)] = np.nan
        return z.reshape(self.height, self.width)

    def segmentation(self) -> np.ndarray:
        return self.item.reshape(self.height, self.width)


def _with_arm(cast, origins, dirs, arm):
    """A (dist, geom, normal) cast with the arm's capsules drawn over it: nearer arm hits win."""
    dist, geom, normal = cast
    if arm:
        da, na = ray_capsules(origins, dirs, arm)
        near = da < dist
        dist[near], geom[near], normal[near] = da[near], ARM_GEOM, na[near]
    return dist, geom, normal


def _board_pixels(board: BoardPlane, camera, T_base_cam: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Grey (0..1) of the board at pixels `idx` (flat indices), averaged over BOARD_SUPERSAMPLE^2 rays
    spread over each pixel: the anti-aliasing a real lens and sensor give, without which corners would
    snap to whole pixels."""
    n = BOARD_SUPERSAMPLE
    off = (np.arange(n) + 0.5) / n - 0.5
    du, dv = (a.ravel() for a in np.meshgrid(off, off))
    u = (idx % camera.width)[:, None] + du[None, :]
    v = (idx // camera.width)[:, None] + dv[None, :]
    rays = camera.rays(np.column_stack([u.ravel(), v.ravel()])) @ np.asarray(T_base_cam, float)[:3, :3].T
    s, local, front = board.intersect(np.asarray(T_base_cam, float)[:3, 3], rays)
    grey = np.where(front, board.grey(local), BOARD_BACK)  # a sub-ray past the edge takes the edge's texel
    return grey.reshape(len(idx), n * n).mean(axis=1)


def trace_scene(world: BinWorld, camera, T_base_cam: np.ndarray, arm=(), board: BoardPlane | None = None) -> Trace:
    """Cast the camera's rays: primary hits, see-through rays at transparent pixels, and reflected rays
    at mirror and shiny pixels. `camera` is a kinematics.camera.Intrinsics; `arm` the arm's capsules
    (kinematics.arm_view.arm_capsules), seen as a diffuse surface with segmentation ARM_SEGMENTATION_ID;
    `board` a calibration board (diffuse, segmentation -1 like the table), drawn where nothing is nearer."""
    origin = np.asarray(T_base_cam, float)[:3, 3].copy()
    dirs, zfac = camera_rays(camera, T_base_cam)
    arm = tuple(arm)
    dist, geom, normal = _with_arm(world.cast_from(origin, dirs, SCENE), origin, dirs, arm)
    board_px = None
    if board is not None:
        db, _, _ = board.intersect(origin, dirs)
        near = np.flatnonzero(db < dist)
        dist[near], geom[near], normal[near] = db[near], BOARD_GEOM, board.T_base_board[:3, 2]
        board_px = (near, _board_pixels(board, camera, T_base_cam, near))
    hit = geom >= 0
    flip = np.einsum("ij,ij->i", normal, dirs) > 0  # make normals face the camera
    normal[flip] *= -1
    item = np.where(hit, world.geom_item[np.maximum(geom, 0)], -1).astype(np.int16)
    item[geom == ARM_GEOM] = ARM_SEGMENTATION_ID
    optical = np.where(hit, world.geom_optical[np.maximum(geom, 0)], DIFFUSE).astype(np.int8)
    bidx = np.flatnonzero(optical == TRANSPARENT)
    behind = world.cast_from(origin, dirs[bidx], OPAQUE)
    ridx = np.flatnonzero((optical == MIRROR) | (optical == SHINY))
    d, n = dirs[ridx], normal[ridx]
    rdir = d - 2.0 * np.einsum("ij,ij->i", d, n)[:, None] * n
    p = origin + d * dist[ridx, None] + 1e-5 * n
    refl = _with_arm(world.cast_each(p, rdir, REFLECTED), p, rdir, arm)  # a mirror facing up shows the arm
    return Trace(camera.height, camera.width, origin, dirs, zfac, dist, geom, normal, item, optical,
                 bidx, behind, ridx, rdir, refl, arm, board_px)


# ---------------------------------------------------------------------------------------- the sensor
def _smooth_gaussian(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    """A unit-variance Gaussian random field with correlation length `sigma_px`."""
    white = rng.standard_normal(shape).astype(np.float32)
    if sigma_px <= 0:
        return white
    f = cv2.GaussianBlur(white, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    return f / max(float(f.std()), 1e-6)


def _blob_uniform(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    """A field uniform on 0..1 at each pixel but patchy: thresholding it gives blobs of a given share."""
    g = _smooth_gaussian(rng, shape, sigma_px)
    return 0.5 * (1.0 + np.tanh(0.7978845608 * (g + 0.044715 * g**3)))  # normal CDF (tanh approximation)


def simulate_depth(world: BinWorld, tr: Trace, T_base_cam: np.ndarray, p: SensorParams,
                   rng: np.random.Generator) -> np.ndarray:
    """The sensor's depth image (H x W float32 m along the optical axis, NaN = no return)."""
    h, w, N = tr.height, tr.width, tr.dist.size
    fb = p.focal_px * p.baseline
    path = tr.dist.copy()  # length of the path the pattern took back to the camera, along each ray
    hole = ~np.isfinite(path)
    extra_sigma = np.zeros(N)  # additive depth noise (m) on top of the disparity noise
    noise_scale = np.ones(N)
    direct = np.ones(N, bool)  # the depth is of a real surface on the ray (projector shadow applies)
    blob = _blob_uniform(rng, (h, w), p.blob_px).ravel()
    points = tr.points
    proj = np.asarray(T_base_cam, float)[:3, :3] @ np.asarray(p.projector_offset) + tr.origin

    # Glare: the surface mirrors the projector into the camera when its normal is near the half vector.
    spec = np.flatnonzero((tr.optical == SHINY) | (tr.optical == MIRROR))
    if spec.size:
        to_cam = -tr.dirs[spec]
        to_proj = proj - points[spec]
        to_proj /= np.linalg.norm(to_proj, axis=1, keepdims=True)
        half = to_cam + to_proj
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        cosang = np.einsum("ij,ij->i", tr.normal[spec], half)
        glare = cosang > np.cos(np.radians(p.glare_deg))
        hole[spec[glare & (rng.random(spec.size) < p.glare_hole)]] = True

    # Transparent: holes, a weak return off the surface, or the surface behind it.
    t = tr.behind_idx
    if t.size:
        u = blob[t]
        bd = tr.behind[0]
        through = u >= p.transparent_hole + p.transparent_surface
        hole[t[u < p.transparent_hole]] = True
        path[t[through]] = bd[through]
        hole[t[through & ~np.isfinite(bd)]] = True
        extra_sigma[t[u >= p.transparent_hole]] = p.transparent_noise

    # Mirrors (and shiny patches acting as mirrors): the reflected path's length, if it comes back.
    r = tr.refl_idx
    if r.size:
        u = blob[r]
        is_mirror = tr.optical[r] == MIRROR
        leg2 = tr.refl[0]
        reflect = np.where(is_mirror, u >= p.mirror_hole, (u < p.shiny_reflect) & (leg2 < p.shiny_reflect_range))
        path[r[reflect]] = tr.dist[r[reflect]] + leg2[reflect]
        hole[r[reflect & ~np.isfinite(leg2)]] = True
        hole[r[is_mirror & ~reflect]] = True
        direct[r[reflect]] = False
        noise_scale[r[~is_mirror & ~reflect]] = p.shiny_noise_scale

    # Projector shadow: the measured surface point must be lit by the projector (light passes
    # through transparent items, so only opaque ones cast shadows).
    chk = np.flatnonzero(direct & ~hole)
    if chk.size:
        target = tr.origin + tr.dirs[chk] * path[chk, None]
        v = target - proj
        L = np.linalg.norm(v, axis=1)
        pd, _, _ = _with_arm(world.cast_from(proj, v / L[:, None], OPAQUE), proj, v / L[:, None], tr.arm)
        hole[chk[pd < L - p.shadow_tolerance]] = True

    # Disparity noise and quantisation.
    z = path * tr.zfac
    cosi = np.clip(np.abs(np.einsum("ij,ij->i", tr.normal, tr.dirs)), 0.05, 1.0)
    sigma_d = p.disparity_noise_px * (1.0 + p.incidence_noise_gain * (1.0 / cosi - 1.0)) * noise_scale
    if p.noise_correlation_px > 0:
        field = (rng.standard_normal(N) + _smooth_gaussian(rng, (h, w), p.noise_correlation_px).ravel()) / np.sqrt(2)
    else:
        field = rng.standard_normal(N)
    with np.errstate(divide="ignore", invalid="ignore"):
        disp = fb / z + sigma_d * field
        if p.subpixel > 0:
            disp = np.round(disp / p.subpixel) * p.subpixel
        z = fb / disp
    z = z + extra_sigma * rng.standard_normal(N)

    # Dropouts along occlusion boundaries (a change of surface with a depth jump), in a band as wide
    # as the matching window, then speckle and the working range.
    zt = tr.true_depth()
    zfill = np.where(np.isfinite(zt), zt, np.float32(p.max_depth))
    gimg = tr.geom.reshape(h, w).astype(np.float32)
    band = p.edge_width_px * _focal_out(tr) / p.focal_px  # in output pixels
    r = max(1, int(round(band / 2)))
    k = np.ones((2 * r + 1,) * 2, np.uint8)
    boundary = (cv2.dilate(gimg, k) != cv2.erode(gimg, k)).ravel()
    edge = boundary & ((cv2.dilate(zfill, k) - cv2.erode(zfill, k)).ravel() > p.edge_threshold)
    # the window's band (2r px across the boundary) may be wider than the sensor's: thin the odds
    hole |= edge & (rng.random(N) < p.edge_dropout * min(1.0, band / (2 * r)))
    hole |= rng.random(N) < p.random_dropout
    hole |= ~(z >= p.min_depth) | ~(z <= p.max_depth) | (disp <= 0)
    z[hole] = np.nan
    return z.astype(np.float32).reshape(h, w)


def _focal_out(tr: Trace) -> float:
    """Focal length (px) of the output image, from the angle between neighbouring centre rays."""
    c = (tr.height // 2) * tr.width + tr.width // 2
    cosang = float(np.clip(tr.dirs[c] @ tr.dirs[c + 1], -1.0, 1.0))
    return 1.0 / max(np.tan(np.arccos(cosang)), 1e-9)

