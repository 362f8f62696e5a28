"""Camera rays: unit directions in the base frame per pixel, cached per intrinsics and pose."""

from __future__ import annotations

from functools import lru_cache

import numpy as np


def camera_rays(camera, T_base_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in base (H*W, 3), row-major over pixels (u, v), and each ray's cosine to
    the optical axis (depth = distance * cosine)."""
    key = (camera.width, camera.height, camera.fx, camera.fy, camera.ppx, camera.ppy, camera.model,
           tuple(camera.coeffs))
    R = np.ascontiguousarray(np.asarray(T_base_cam, float)[:3, :3])
    return _rays_base(key, R.tobytes())


@lru_cache(maxsize=8)
def _rays_base(key, R_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    r_cam, zfac = _rays_cam(key)
    dirs = r_cam @ np.frombuffer(R_bytes).reshape(3, 3).T
    dirs.flags.writeable = False  # shared between frames
    return dirs, zfac


@lru_cache(maxsize=8)
def _rays_cam(key) -> tuple[np.ndarray, np.ndarray]:
    from kinematics.camera import Intrinsics

    w, h, fx, fy, ppx, ppy, model, coeffs = key
    cam = Intrinsics(w, h, fx, fy, ppx, ppy, model, coeffs)
    v, u = np.mgrid[0:h, 0:w].astype(float)
    r = cam.rays(np.column_stack([u.ravel(), v.ravel()]))
    norm = np.linalg.norm(r, axis=1)
    r, zfac = r / norm[:, None], 1.0 / norm
    r.flags.writeable = zfac.flags.writeable = False  # cached: shared by every caller
    return r, zfac


def ray_capsules(origins: np.ndarray, dirs: np.ndarray, capsules) -> tuple[np.ndarray, np.ndarray]:
    """Rays against capsules (a, b, radius) in base: (distance (N,), unit normal (N, 3)) of the nearest
    hit in front of each ray's origin, inf where none. `origins` is one point (3,) or one per ray (N, 3);
    `dirs` (N, 3) unit vectors. The arm's proxies (kinematics.arm_view), which the MuJoCo scene lacks."""
    d = np.asarray(dirs, float)
    n = len(d)
    o = np.broadcast_to(np.asarray(origins, float), (n, 3))
    best = np.full(n, np.inf)
    normal = np.zeros((n, 3))
    for a, b, r in capsules:
        a, b = np.asarray(a, float), np.asarray(b, float)
        ba = b - a
        baba = float(ba @ ba)
        oa = o - a
        bard, baoa, rdoa = d @ ba, oa @ ba, np.einsum("ij,ij->i", d, oa)
        oaoa = np.einsum("ij,ij->i", oa, oa)
        # The cylinder's side (Inigo Quilez's capsule intersection), then the end spheres.
        k2 = baba - bard * bard
        k1 = baba * rdoa - baoa * bard
        k0 = baba * oaoa - baoa * baoa - r * r * baba
        h = k1 * k1 - k2 * k0
        t = np.full(n, np.inf)
        ok = (h >= 0) & (k2 > 1e-12)
        with np.errstate(invalid="ignore", divide="ignore"):
            ts = (-k1 - np.sqrt(np.where(ok, h, 0.0))) / np.where(ok, k2, 1.0)
        y = baoa + ts * bard
        side = ok & (y > 0) & (y < baba) & (ts > 0)
        t[side] = ts[side]
        for c in (a, b):  # the hemispherical ends: a sphere each, nearest hit kept
            oc = o - c
            bb = np.einsum("ij,ij->i", d, oc)
            cc = np.einsum("ij,ij->i", oc, oc) - r * r
            hh = bb * bb - cc
            ts = -bb - np.sqrt(np.maximum(hh, 0.0))
            cap = (hh >= 0) & (ts > 0) & (ts < t)
            t[cap] = ts[cap]
        closer = t < best
        if closer.any():
            p = o[closer] + d[closer] * t[closer, None]
            s = np.clip(((p - a) @ ba) / baba, 0.0, 1.0)
            nrm = p - (a + s[:, None] * ba)
            normal[closer] = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
            best[closer] = t[closer]
    return best, normal
