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

Parameters come from the config's free-form `camera.sensor` dict; every key, its default and meaning
is in `PARAMS` below (defaults: a RealSense D415-like sensor at its native 1280x720 resolution).

What the defaults give over bin piles at ~0.85 m (valid returns against the true surface; holes apart),
the ranges tests/test_sim_sensor.py holds them to, and typical values (`python bench/sim.py --rmse`):

    class        RMSE range     holes range   typical RMSE / holes
    diffuse      < 5 mm         < 15 %        2 mm / 8 %
    shiny        5 - 80 mm      2 - 35 %      20 mm / 14 %
    transparent  30 - 250 mm    20 - 65 %     75-100 mm / 40 %
    mirror       0.3 - 5 m      15 - 65 %     1.5-2.6 m / 36 %
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np

from cell.config import ConfigError
from sim_drivers.raycast import camera_rays
from sim_drivers.scene import OPAQUE, REFLECTED, SCENE
from sim_drivers.world import BinWorld

DIFFUSE, SHINY, TRANSPARENT, MIRROR = 0, 1, 2, 3

# name: (default, kind, meaning). kinds: pos (> 0), nonneg (>= 0), prob (0..1), vec3, deg (0..90), choice.
PARAMS: dict[str, tuple[Any, str, str]] = {
    "focal_px": (920.0, "pos", "focal length (px) of the depth imager at its native resolution; with the "
                 "baseline it sets disparity d = focal_px * baseline / z"),
    "baseline": (0.055, "pos", "triangulation baseline (m), projector/second imager to the depth imager"),
    "projector_offset": ((0.055, 0.0, 0.0), "vec3", "projector position in the camera optical frame (m): "
                         "where projector shadows fall"),
    "disparity_noise_px": (0.08, "nonneg", "RMS disparity matching error (px) on a frontal diffuse surface"),
    "subpixel": (1.0 / 32, "nonneg", "disparity quantisation step (px); 0 disables"),
    "noise_correlation_px": (1.5, "nonneg", "correlation length (output px) of the matching noise; 0: white"),
    "incidence_noise_gain": (1.0, "nonneg", "noise grows by 1 + gain * (1/cos(incidence) - 1)"),
    "min_depth": (0.28, "pos", "closest depth (m) the sensor reports; nearer is a hole"),
    "max_depth": (10.0, "pos", "farthest depth (m) the sensor reports; farther is a hole"),
    "edge_threshold": (0.01, "pos", "depth jump (m) across an occlusion boundary that counts as a depth edge"),
    "edge_width_px": (6.0, "pos", "width (native px) of the band around depth edges where matching may fail"),
    "edge_dropout": (0.5, "prob", "fraction of depth-edge band pixels with no depth"),
    "random_dropout": (0.002, "prob", "fraction of pixels with no depth anywhere (speckle)"),
    "shadow_tolerance": (0.003, "pos", "occlusion margin (m) of the projector shadow test"),
    "transparent_hole": (0.35, "prob", "fraction of transparent-surface pixels with no depth"),
    "transparent_surface": (0.25, "prob", "fraction returning the transparent surface itself (noisy); the "
                            "rest see through to what lies behind"),
    "transparent_noise": (0.012, "nonneg", "extra depth noise (m, std) on returns through or off a "
                          "transparent surface (refraction, weak pattern)"),
    "mirror_hole": (0.3, "prob", "fraction of mirror pixels with no depth; the rest report the reflected path"),
    "glare_deg": (8.0, "deg", "shiny/mirror pixels whose normal is within this angle of the "
                  "camera-projector half vector are saturated by glare"),
    "glare_hole": (0.9, "prob", "fraction of glare pixels with no depth"),
    "shiny_noise_scale": (3.0, "pos", "disparity noise multiplier on shiny surfaces"),
    "shiny_reflect": (0.15, "prob", "fraction of shiny pixels that report an inter-reflection: the path via "
                      "the surface the reflected ray meets, if that is near"),
    "shiny_reflect_range": (0.3, "pos", "farthest reflected leg (m) a shiny surface's inter-reflection "
                            "outshines its own pattern at"),
    "blob_px": (3.0, "pos", "size (output px) of the patches in which holes and returns come on "
                "transparent, mirror and shiny surfaces"),
    "rgb": ("raycast", ("raycast", "egl"), "colour image renderer: ray-cast shading (runs anywhere) or "
            "MuJoCo's OpenGL renderer through EGL (needs libEGL, MUJOCO_GL=egl)"),
    "rgb_noise": (2.0, "nonneg", "colour image noise (std, 8-bit levels)"),
    "ambient": (0.35, "prob", "ambient share of the ray-cast shading"),
}


@dataclass(frozen=True)
class SensorParams:
    focal_px: float = 920.0
    baseline: float = 0.055
    projector_offset: tuple[float, float, float] = (0.055, 0.0, 0.0)
    disparity_noise_px: float = 0.08
    subpixel: float = 1.0 / 32
    noise_correlation_px: float = 1.5
    incidence_noise_gain: float = 1.0
    min_depth: float = 0.28
    max_depth: float = 10.0
    edge_threshold: float = 0.01
    edge_width_px: float = 6.0
    edge_dropout: float = 0.5
    random_dropout: float = 0.002
    shadow_tolerance: float = 0.003
    transparent_hole: float = 0.35
    transparent_surface: float = 0.25
    transparent_noise: float = 0.012
    mirror_hole: float = 0.3
    glare_deg: float = 8.0
    glare_hole: float = 0.9
    shiny_noise_scale: float = 3.0
    shiny_reflect: float = 0.15
    shiny_reflect_range: float = 0.3
    blob_px: float = 3.0
    rgb: str = "raycast"
    rgb_noise: float = 2.0
    ambient: float = 0.35

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "SensorParams":
        """Validate `camera.sensor`: unknown keys and bad values are a ConfigError naming the key."""
        errors, kw = [], {}
        for key, value in (d or {}).items():
            where = f"camera.sensor.{key}"
            if key not in PARAMS:
                errors.append(f"{where}: unknown parameter (known: {', '.join(PARAMS)})")
                continue
            try:
                kw[key] = _check(value, PARAMS[key][1])
            except ValueError as exc:
                errors.append(f"{where}: {exc} (got {value!r})")
        if not errors and kw.get("transparent_hole", cls.transparent_hole) + kw.get(
                "transparent_surface", cls.transparent_surface) > 1:
            errors.append("camera.sensor.transparent_surface: transparent_hole + transparent_surface must be <= 1")
        if not errors and kw.get("min_depth", cls.min_depth) >= kw.get("max_depth", cls.max_depth):
            errors.append("camera.sensor.min_depth: must be below camera.sensor.max_depth")
        if errors:
            raise ConfigError("invalid sensor model parameters\n  " + "\n  ".join(errors))
        return cls(**kw)


def _check(value: Any, kind) -> Any:
    if isinstance(kind, tuple):
        if value not in kind:
            raise ValueError(f"must be one of {', '.join(kind)}")
        return value
    if kind == "vec3":
        if not (isinstance(value, (list, tuple)) and len(value) == 3):
            raise ValueError("must be a list of 3 numbers (m)")
        return tuple(_number(v) for v in value)
    v = _number(value)
    if kind == "pos" and not v > 0:
        raise ValueError("must be > 0")
    if kind == "nonneg" and not v >= 0:
        raise ValueError("must be >= 0")
    if kind == "prob" and not 0 <= v <= 1:
        raise ValueError("must be between 0 and 1")
    if kind == "deg" and not 0 <= v <= 90:
        raise ValueError("must be an angle between 0 and 90 degrees")
    return v


def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ValueError("must be a finite number")
    return float(v)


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

    @property
    def points(self) -> np.ndarray:
        return self.origin + self.dirs * np.where(np.isfinite(self.dist), self.dist, 0.0)[:, None]

    def true_depth(self) -> np.ndarray:
        z = (self.dist * self.zfac).astype(np.float32)
        z[~np.isfinite(z)] = np.nan
        return z.reshape(self.height, self.width)

    def segmentation(self) -> np.ndarray:
        return self.item.reshape(self.height, self.width)


def trace_scene(world: BinWorld, camera, T_base_cam: np.ndarray) -> Trace:
    """Cast the camera's rays: primary hits, see-through rays at transparent pixels, and reflected rays
    at mirror and shiny pixels. `camera` is a kinematics.camera.CameraModel."""
    origin = np.asarray(T_base_cam, float)[:3, 3].copy()
    dirs, zfac = camera_rays(camera, T_base_cam)
    dist, geom, normal = world.cast_from(origin, dirs, SCENE)
    hit = geom >= 0
    flip = np.einsum("ij,ij->i", normal, dirs) > 0  # make normals face the camera
    normal[flip] *= -1
    item = np.where(hit, world.geom_item[np.maximum(geom, 0)], -1).astype(np.int16)
    optical = np.where(hit, world.geom_optical[np.maximum(geom, 0)], DIFFUSE).astype(np.int8)
    bidx = np.flatnonzero(optical == TRANSPARENT)
    behind = world.cast_from(origin, dirs[bidx], OPAQUE)
    ridx = np.flatnonzero((optical == MIRROR) | (optical == SHINY))
    d, n = dirs[ridx], normal[ridx]
    rdir = d - 2.0 * np.einsum("ij,ij->i", d, n)[:, None] * n
    p = origin + d * dist[ridx, None] + 1e-5 * n
    refl = world.cast_each(p, rdir, REFLECTED)
    return Trace(camera.height, camera.width, origin, dirs, zfac, dist, geom, normal, item, optical,
                 bidx, behind, ridx, rdir, refl)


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
        pd, _, _ = world.cast_from(proj, v / L[:, None], OPAQUE)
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


def sensor_params(cfg) -> SensorParams:
    """The validated `camera.sensor` of a Config."""
    return SensorParams.from_dict(cfg.camera.sensor)


assert [f.name for f in fields(SensorParams)] == list(PARAMS), "PARAMS and SensorParams must match"
assert all(getattr(SensorParams, k) == v[0] for k, v in PARAMS.items()), "PARAMS defaults must match"
