"""What `cell camera view` draws: the camera's colour and depth images side by side with the cell's geometry
projected into them through camera.T_base_cam and the frame's own intrinsics, so an operator sees at a
glance whether the calibration is right (a bin's rim outline lies on its rim, or it does not).

Drawn in both panels: each bin's rim (thick) and floor (thin) outline, turned by its yaw (cell.safety.Box);
the safety workspace box; the arm's capsule proxies at the camera-clear pose fattened by arm.view_margin
(kinematics.arm_view: the region `cell check-config` keeps out of the bins' view); the last pokes from the
store at their contact pixel g, green for y = 1 and red for y = 0.

Pure functions of a frame, a config and pokes, returning images: testable without a camera. Straight edges
are sampled every few millimetres before projection, so a distorted lens bends them as it bends the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cell.safety import Box, SafetyLimits
from kinematics import CameraModel

EDGE_STEP = 0.005  # m between the points each 3-D edge is sampled at
MIN_DEPTH = 0.05  # m: points closer to the camera plane than this (or behind it) are not drawn
VIEW_WIDTH = 512  # px: small frames are enlarged (by a whole factor) to at least this width per panel
SHIFT = 4  # fractional bits of the drawing coordinates (cv2's `shift`)

# RGB colours, each used by one kind of overlay only (tests find a drawing by its colour).
RIM = {"A": (255, 220, 0), "B": (0, 220, 255)}
FLOOR = {"A": (170, 120, 0), "B": (0, 120, 170)}
WORKSPACE = (255, 0, 255)
CLEAR_ARM = (255, 255, 255)
POKE = {1: (0, 255, 0), 0: (255, 40, 40)}


@dataclass(frozen=True)
class PokeMark:
    """A stored poke to draw: its contact pixel g (in the grid of an image width x height) and outcome y."""

    u: float
    v: float
    y: int
    width: int
    height: int


def project(points_base: np.ndarray, T_base_cam: np.ndarray, model: CameraModel) -> np.ndarray:
    """(N, 3) base-frame points -> (N, 2) pixels; NaN where a point is (nearly) behind the camera or so far
    outside the image that drawing it would overflow."""
    T = np.linalg.inv(np.asarray(T_base_cam, float))
    pc = np.asarray(points_base, float) @ T[:3, :3].T + T[:3, 3]
    uv = model.project(pc)
    far = 8 * max(model.width, model.height)
    bad = (pc[:, 2] < MIN_DEPTH) | ~np.all(np.abs(uv) < far, axis=1)
    uv[bad] = np.nan
    return uv


def sample_loop(corners: np.ndarray, closed: bool = True, step: float = EDGE_STEP) -> np.ndarray:
    """Points along the polygon through `corners` (K, 3), every `step` m, the corners included."""
    pts = corners if not closed else np.vstack([corners, corners[:1]])
    out = []
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    out.append(pts[-1:])
    return np.vstack(out)


def split_finite(uv: np.ndarray) -> list[np.ndarray]:
    """A projected polyline cut where it has no pixels (NaN): the runs of two or more finite points."""
    ok = np.all(np.isfinite(uv), axis=1)
    runs, start = [], None
    for i, good in enumerate([*ok, False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            if i - start >= 2:
                runs.append(uv[start:i])
            start = None
    return runs


def box_outline(box: Box, z: float, T_base_cam: np.ndarray, model: CameraModel) -> list[np.ndarray]:
    """A (possibly rotated) box's footprint at height z, projected: polylines of pixels."""
    xy = box.corners_xy()
    corners = np.column_stack([xy, np.full(len(xy), z)])
    return split_finite(project(sample_loop(corners), T_base_cam, model))


def workspace_edges(box: Box, T_base_cam: np.ndarray, model: CameraModel) -> list[np.ndarray]:
    """The workspace box's twelve edges, projected."""
    lo, hi = box.lo, box.hi
    lines = [box_outline(box, z, T_base_cam, model) for z in (lo[2], hi[2])]
    for x, y in box.corners_xy():
        edge = sample_loop(np.array([[x, y, lo[2]], [x, y, hi[2]]]), closed=False)
        lines.append(split_finite(project(edge, T_base_cam, model)))
    return [run for group in lines for run in group]


def clear_pose_q(cfg, robot) -> np.ndarray | None:
    """The joint angles of arm.camera_clear (its q, or the IK of its pose from arm.home_q); None without one
    or when its pose is out of reach (`cell check-config` says why)."""
    from kinematics import IKError

    clear = cfg.arm.camera_clear
    if clear is None:
        return None
    if clear.q is not None:
        return np.asarray(clear.q, float)
    try:
        return robot.ik(clear.pose.matrix(), np.asarray(cfg.arm.home_q, float))
    except IKError:
        return None


def arm_discs(caps, margin: float, T_base_cam: np.ndarray, model: CameraModel, step: float = 0.01):
    """The capsules (a, b, radius) fattened by `margin`, as discs (centre (2,), radius px) along their axes: the
    image region the arm covers. Each disc's radius is its sphere's at that depth."""
    f = 0.5 * (model.fx + model.fy)
    T = np.linalg.inv(np.asarray(T_base_cam, float))
    discs = []
    for a, b, r in caps:
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        p = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        z = (p @ T[:3, :3].T + T[:3, 3])[:, 2]
        uv = project(p, T_base_cam, model)
        for c, d in zip(uv, z, strict=True):
            if np.all(np.isfinite(c)):
                discs.append((c, (r + margin) * f / d))
    return discs


def colour_depth(depth: np.ndarray) -> np.ndarray:
    """Depth (m, NaN or 0 holes) as an RGB image: near red to far blue (OpenCV's turbo map over the 1st-99th
    percentile of the valid depths), holes black."""
    d = np.asarray(depth, float)
    valid = np.isfinite(d) & (d > 0)
    out = np.zeros((*d.shape, 3), np.uint8)
    if not valid.any():
        return out
    near, far = np.percentile(d[valid], [1, 99])
    t = np.clip((d - near) / max(far - near, 1e-6), 0.0, 1.0)
    lut = cv2.applyColorMap(np.round(255 * (1.0 - np.nan_to_num(t))).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = cv2.cvtColor(lut, cv2.COLOR_BGR2RGB)[valid]
    return out


def _to_view(uv: np.ndarray, scale: int) -> np.ndarray:
    """Frame pixels (pixel centres at integers) -> fixed-point coordinates in the enlarged view."""
    return np.round(((np.asarray(uv, float) + 0.5) * scale - 0.5) * (1 << SHIFT)).astype(np.int32)


def _polylines(img, lines, colour, thickness, scale) -> None:
    for line in lines:
        cv2.polylines(img, [_to_view(line, scale)], False, colour, thickness, cv2.LINE_8, SHIFT)


def auto_scale(width: int) -> int:
    return max(1, int(np.ceil(VIEW_WIDTH / max(width, 1))))


def overlay(image: np.ndarray, frame_model: CameraModel, cfg, pokes=(), robot=None, scale: int = 1,
            legend: bool = True) -> np.ndarray:
    """`image` (RGB, the frame's size times `scale`) with the cell's geometry drawn in (module doc)."""
    from kinematics.arm_view import arm_capsules

    img = np.ascontiguousarray(image).copy()
    T = cfg.camera.T_base_cam.matrix()
    limits = SafetyLimits(cfg)
    _polylines(img, workspace_edges(limits.workspace, T, frame_model), WORKSPACE, 1, scale)
    if robot is not None and (q := clear_pose_q(cfg, robot)) is not None:
        mask = np.zeros(img.shape[:2], np.uint8)
        for c, r in arm_discs(arm_capsules(robot, q), cfg.arm.view_margin, T, frame_model):
            cv2.circle(mask, tuple(int(v) for v in _to_view(c, scale)), int(round(r * scale * (1 << SHIFT))), 255, -1,
                       cv2.LINE_8, SHIFT)
        region = mask > 0
        img[region] = (0.6 * img[region] + 0.4 * np.array(CLEAR_ARM)).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, CLEAR_ARM, 1)
    for name, box in limits.bins.items():
        _polylines(img, box_outline(box, box.lo[2], T, frame_model), FLOOR[name], 1, scale)
    for name, box in limits.bins.items():  # the rims last: nothing draws over them
        _polylines(img, box_outline(box, box.hi[2], T, frame_model), RIM[name], 2 if scale > 1 else 1, scale)
    w, h = frame_model.width, frame_model.height
    for p in pokes:
        uv = np.array([p.u * w / p.width, p.v * h / p.height]) if (p.width, p.height) != (w, h) else np.array([p.u, p.v])
        centre, r = tuple(int(v) for v in _to_view(uv, scale)), max(2.0, 1.5 * scale) * (1 << SHIFT)
        cv2.circle(img, centre, int(r + (1 << SHIFT)), (0, 0, 0), -1, cv2.LINE_8, SHIFT)  # a dark ring around it
        cv2.circle(img, centre, int(r), POKE[int(bool(p.y))], -1, cv2.LINE_8, SHIFT)
    if legend:
        _legend(img, scale)
    return img


def _legend(img: np.ndarray, scale: int) -> None:
    """The overlays' names in their colours, top left, on a dark backing so they read on any image."""
    items = [("rim A (pick)", RIM["A"]), ("rim B (place)", RIM["B"]), ("floors", FLOOR["A"]), ("workspace", WORKSPACE),
             ("camera-clear arm", CLEAR_ARM), ("poke y=1", POKE[1]), ("poke y=0", POKE[0])]
    size = 0.35 if scale < 3 else 0.45
    line = int(round(14 * size / 0.35))
    if img.shape[0] < line * len(items) + 4 or img.shape[1] < 120:
        return  # too small to carry a legend
    width = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, size, 1)[0][0] for t, _ in items) + 8
    back = img[:line * len(items) + 6, :width]
    back[:] = (0.35 * back).astype(np.uint8)
    for i, (text, colour) in enumerate(items):
        cv2.putText(img, text, (4, line * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, size, colour, 1, cv2.LINE_AA)


def render_view(frame, cfg, pokes=(), robot=None, scale: int | None = None, legend: bool = True) -> np.ndarray:
    """The frame's colour image and its colourised depth side by side (RGB, H*scale x 2*W*scale), each with
    the cell's geometry drawn in. `scale`: the enlargement (default: small frames to VIEW_WIDTH wide)."""
    model = CameraModel.from_intrinsics(frame.intrinsics)
    s = auto_scale(model.width) if scale is None else int(scale)
    size = (model.width * s, model.height * s)
    panels = []
    for i, img in enumerate((frame.rgb, colour_depth(frame.depth))):
        big = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST) if s > 1 else img
        panels.append(overlay(big, model, cfg, pokes, robot, s, legend and i == 0))
    return np.hstack(panels)


def read_pokes(data_dir, n: int) -> list[PokeMark]:
    """The last `n` pokes with a contact pixel in the store at `data_dir` (none where there is no store yet)."""
    from pathlib import Path

    from store import DB_NAME, StoreReader

    root = Path(data_dir).expanduser()
    if n <= 0 or not (root / DB_NAME).is_file():
        return []
    with StoreReader.open(root) as store:
        last = store.last_id()
        rows = store.rows(["id", "g_u", "g_v", "y", "width", "height"], after_id=max(0, last - 4 * n))
    rows = [r for r in rows if r["g_u"] is not None and r["g_v"] is not None][-n:]
    return [PokeMark(float(r["g_u"]), float(r["g_v"]), int(r["y"]), int(r["width"]), int(r["height"])) for r in rows]
