"""What calibration knows, per pixel: the empty bins' surface along each pixel's ray, the walls, the ray.

The cell's geometry (`CellGeometry`: the bins' inner boxes and the camera's pose in the base frame, and the
tallest item's height where the config knows it) is written by the daemon into its store's meta under
`META_KEY` (docs/store.md); `model/` reads it from there, so it never imports `cell/`.

For each pixel (u, v) of a pinhole camera the ray in the camera frame is r = ((u - ppx)/fx, (v - ppy)/fy, 1),
so a point at parameter t on it has depth t along the optical axis, the unit of the records' depth. In the
base frame the ray starts at the camera's origin o and runs along R r. A bin is a convex box open at its
rim: the ray enters it where it crosses the rim's plane inside the footprint, and then meets its floor
(when the floor point is inside the footprint too) or else an inner wall. A ray whose rim point lies outside
every footprint misses the bins (a wall top, the table): no bound is known there.

Maps (`geometry_maps`), each (..., H, W):
- `surface`: the empty bin's depth along the ray (floor or inner wall); outside the bins the depth of the
  lowest floor's plane, a filler the `inside` map flags;
- `inside`: 1 where the ray meets a bin's floor, else 0;
- `wall`: signed distance (m) in the base x/y plane from the ray's surface point to the nearest wall of the
  bin it is in (positive inside; 0 on a wall; outside, minus the rim point's distance to the nearest footprint);
- `ray_x`, `ray_y`: the ray's normalised image coordinates (u - ppx)/fx, (v - ppy)/fy;
- `near`, `far`: the plausible range of a reading (`plausible`): from the plane of floor + max item height
  to the empty surface; 0 and inf outside the bins (no bound).
Lens distortion is ignored (pinhole): the aligned depth streams the cell uses are undistorted or nearly so.
The schema (`CellGeometry`) needs numpy only; the maps import torch where they are computed, so the daemon, which
writes the meta at start, does not pay torch's import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

META_KEY = "cell_geometry"
META_VERSION = 1
DEFAULT_MAX_ITEM_HEIGHT = 0.35  # m above the floor: a pile of the tallest items (0.27 m seen in the consumer sim)
DEFAULT_MARGIN = 0.015  # m: the sensor's noise allowed past either bound
MAP_NAMES = ("surface", "inside", "wall", "ray_x", "ray_y", "near", "far")


class GeometryError(ValueError):
    """A cell geometry (meta) that does not describe bins and a camera."""


@dataclass(frozen=True)
class BinBox:
    """A bin's inner volume in the base frame: centre of its floor (x, y), half extents, yaw about z, floor and rim z."""

    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float
    floor_z: float
    rim_z: float

    def to_dict(self) -> dict:
        return {"center_xy": [self.cx, self.cy], "half_xy": [self.hx, self.hy], "yaw": self.yaw,
                "floor_z": self.floor_z, "rim_z": self.rim_z}

    @classmethod
    def from_dict(cls, d: dict, what: str) -> BinBox:
        try:
            (cx, cy), (hx, hy) = d["center_xy"], d["half_xy"]
            box = cls(float(cx), float(cy), float(hx), float(hy), float(d.get("yaw", 0.0)), float(d["floor_z"]), float(d["rim_z"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise GeometryError(f"{what}: needs center_xy, half_xy, floor_z and rim_z ({exc!r})") from None
        vals = (box.cx, box.cy, box.hx, box.hy, box.yaw, box.floor_z, box.rim_z)
        if not all(math.isfinite(v) for v in vals) or box.hx <= 0 or box.hy <= 0 or box.rim_z <= box.floor_z:
            raise GeometryError(f"{what}: half extents must be > 0 and the rim above the floor (got {box.to_dict()})")
        return box


@dataclass(frozen=True)
class CellGeometry:
    bins: dict[str, BinBox]  # by the records' bin names, "A" (the config's pick bin) and "B"
    T_base_cam: np.ndarray | None = None  # 4 x 4; None: each record's own
    max_item_height: float | None = None  # m above the floor; None: DEFAULT_MAX_ITEM_HEIGHT

    @property
    def item_height(self) -> float:
        return DEFAULT_MAX_ITEM_HEIGHT if self.max_item_height is None else float(self.max_item_height)

    def to_meta(self) -> dict:
        return {"version": META_VERSION, "frame": "base", "units": "m",
                "bins": {k: b.to_dict() for k, b in self.bins.items()},
                "T_base_cam": None if self.T_base_cam is None else np.asarray(self.T_base_cam, float).tolist(),
                "max_item_height": self.max_item_height}

    @classmethod
    def from_meta(cls, meta: dict) -> CellGeometry:
        what = f"store meta {META_KEY}"
        if not isinstance(meta, dict) or not isinstance(meta.get("bins"), dict) or not meta["bins"]:
            raise GeometryError(f"{what}: needs a non-empty 'bins' mapping")
        if meta.get("version", META_VERSION) != META_VERSION:
            raise GeometryError(f"{what}: version {meta.get('version')!r}, this code reads {META_VERSION}")
        bins = {str(k): BinBox.from_dict(v, f"{what}.bins.{k}") for k, v in meta["bins"].items()}
        T = meta.get("T_base_cam")
        if T is not None:
            T = np.asarray(T, float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise GeometryError(f"{what}.T_base_cam: must be a finite 4 x 4 matrix")
        h = meta.get("max_item_height")
        if h is not None and not (isinstance(h, (int, float)) and 0 < h < 10):
            raise GeometryError(f"{what}.max_item_height: must be a height in metres > 0 or null (got {h!r})")
        return cls(bins, T, None if h is None else float(h))


def read_geometry(store_reader) -> CellGeometry | None:
    """A store's cell geometry (a `store.StoreReader`), or None where the store has none."""
    meta = store_reader.get_meta_json(META_KEY)
    return None if meta is None else CellGeometry.from_meta(meta)


# ----------------------------------------------------------------------------------------------- maps
def native_grid(h: int, w: int, native_hw: tuple[int, int] | None = None, origin=None, device=None):
    """(u, v) pixel coordinates in the native frame of an (h, w) input: a resize of the whole native frame
    (`native_hw`, pixel centres mapped as F.interpolate's align_corners=False does), or with `origin`
    ((B, 2) native (x0, y0) of crops at native resolution) crops of it. Returns (1 or B, h, w) each."""
    import torch

    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float64, device=device),
                            torch.arange(w, dtype=torch.float64, device=device), indexing="ij")
    if origin is not None:
        o = torch.as_tensor(origin, dtype=torch.float64, device=device).view(-1, 2)
        return uu[None] + o[:, 0, None, None], vv[None] + o[:, 1, None, None]
    nh, nw = native_hw or (h, w)
    return ((uu + 0.5) * nw / w - 0.5)[None], ((vv + 0.5) * nh / h - 0.5)[None]


def geometry_maps(geom: CellGeometry, intrinsics: dict, u: torch.Tensor, v: torch.Tensor,
                  T_base_cam=None) -> dict[str, torch.Tensor]:
    """The maps of the module's docstring at native pixel coordinates (u, v) (any equal shapes, e.g. from
    `native_grid`), for a camera of `intrinsics` (fx, fy, ppx, ppy at native resolution) at `T_base_cam`
    (default the geometry's). float32 tensors of u's shape, on u's device."""
    import torch

    T = geom.T_base_cam if T_base_cam is None else T_base_cam
    if T is None:
        raise GeometryError("no camera pose: neither the geometry nor the record gives T_base_cam")
    T = torch.as_tensor(np.asarray(T, float), dtype=torch.float64, device=u.device)
    rx = (u.double() - float(intrinsics["ppx"])) / float(intrinsics["fx"])
    ry = (v.double() - float(intrinsics["ppy"])) / float(intrinsics["fy"])
    R, o = T[:3, :3], T[:3, 3]
    dx = R[0, 0] * rx + R[0, 1] * ry + R[0, 2]  # the ray's direction in base per unit of optical depth
    dy = R[1, 0] * rx + R[1, 1] * ry + R[1, 2]
    dz = R[2, 0] * rx + R[2, 1] * ry + R[2, 2]
    down = dz < -1e-9
    safe_dz = torch.where(down, dz, torch.full_like(dz, -1e-9))

    def at_z(z: float) -> torch.Tensor:  # depth along the optical axis where the ray crosses the plane z
        t = (z - o[2]) / safe_dz
        return torch.where(down & (t > 0), t, torch.full_like(t, math.inf))

    inf = torch.full_like(rx, math.inf)
    surface, near, far = inf.clone(), torch.zeros_like(rx), inf.clone()
    inside, wall = torch.zeros_like(rx), torch.full_like(rx, -math.inf)
    lowest = min(b.floor_z for b in geom.bins.values())
    for b in geom.bins.values():
        c, s = math.cos(b.yaw), math.sin(b.yaw)

        def local(t, b=b, c=c, s=s):  # the signed distance of the ray's point at depth t to the bin's walls (x/y)
            px, py = o[0] + t * dx - b.cx, o[1] + t * dy - b.cy
            lx, ly = c * px + s * py, -s * px + c * py
            return torch.minimum(b.hx - lx.abs(), b.hy - ly.abs())

        t_rim, t_floor = at_z(b.rim_z), at_z(b.floor_z)
        rim_in = torch.isfinite(t_rim) & (local(torch.nan_to_num(t_rim, posinf=0.0)) >= 0)
        floor_d = local(torch.nan_to_num(t_floor, posinf=0.0))
        hits_floor = rim_in & torch.isfinite(t_floor) & (floor_d >= 0)
        t_wall = _slab_exit(o, dx, dy, b, c, s)  # where the ray leaves the footprint's prism
        here = rim_in & (surface == math.inf)  # a ray enters one bin at most (their footprints do not overlap)
        surf = torch.where(hits_floor, t_floor, torch.minimum(t_wall, t_floor))
        surface = torch.where(here, surf, surface)
        inside = torch.where(here & hits_floor, 1.0, inside)
        wall = torch.where(here, torch.where(hits_floor, floor_d, 0.0), wall)
        wall = torch.where(~rim_in & (surface == math.inf), torch.maximum(wall, local(torch.nan_to_num(t_rim, posinf=0.0))), wall)
        top = at_z(b.floor_z + geom.item_height)
        near = torch.where(here, torch.where(torch.isfinite(top), top, 0.0), near)
        far = torch.where(here, surf, far)
    outside = surface == math.inf
    surface = torch.where(outside, at_z(lowest), surface)
    f32 = {"surface": surface, "inside": inside, "wall": torch.nan_to_num(wall, neginf=-1.0), "ray_x": rx, "ray_y": ry,
           "near": near, "far": far}
    return {k: t.float() for k, t in f32.items()}


def _slab_exit(o, dx, dy, b: BinBox, c: float, s: float) -> torch.Tensor:
    """Depth along the optical axis where the ray leaves the bin's footprint (an infinite prism about z)."""
    import torch

    px, py = o[0] - b.cx, o[1] - b.cy
    lx0, ly0 = c * px + s * py, -s * px + c * py
    ldx, ldy = c * dx + s * dy, -s * dx + c * dy
    out = torch.full_like(dx, math.inf)
    for p0, d, half in ((lx0, ldx, b.hx), (ly0, ldy, b.hy)):
        moving = d.abs() > 1e-12
        t = torch.where(d > 0, (half - p0) / torch.where(moving, d, 1.0), (-half - p0) / torch.where(moving, d, 1.0))
        out = torch.minimum(out, torch.where(moving, t, torch.full_like(t, math.inf)))
    return out


def plausible(depth: torch.Tensor, near: torch.Tensor, far: torch.Tensor, margin: float = DEFAULT_MARGIN) -> torch.Tensor:
    """Sensor depth (m; NaN, 0 or negative = hole) with the readings the cell's geometry rules out made
    holes (NaN): deeper than the empty bin's surface along the ray plus `margin` (a mirror's reflection, say),
    or nearer than the tallest item allows less `margin`. `near`/`far` broadcast against `depth`."""
    import torch

    d = depth.float()
    ok = torch.isfinite(d) & (d > 0) & (d <= far + margin) & (d >= near - margin)
    return torch.where(ok, d, torch.nan)


def plausible_np(depth: np.ndarray, maps: dict[str, torch.Tensor], margin: float = DEFAULT_MARGIN) -> np.ndarray:
    """`plausible` of one (H, W) numpy depth map with (1, H, W) or (H, W) maps: float32, NaN holes."""
    import torch

    near, far = maps["near"].reshape(depth.shape), maps["far"].reshape(depth.shape)
    return plausible(torch.from_numpy(np.asarray(depth, np.float32)), near, far, margin).numpy()


def frame_maps(geom: CellGeometry, record: dict, h: int | None = None, w: int | None = None) -> dict[str, torch.Tensor]:
    """The maps of a store record's camera (its intrinsics, width, height and T_base_cam) at (h, w) (default
    its native size), as (h, w) float32 tensors."""
    nh, nw = int(record["height"]), int(record["width"])
    u, v = native_grid(h or nh, w or nw, (nh, nw))
    T = record.get("T_base_cam")
    maps = geometry_maps(geom, record["intrinsics"], u, v, T_base_cam=None if T is None else np.asarray(T, float).reshape(4, 4))
    return {k: m[0] for k, m in maps.items()}


# ------------------------------------------------------------------------------------------- training
def stores_geometry(roots) -> tuple[CellGeometry | None, str | None]:
    """The stores' cell geometry (`META_KEY`), or (None, why not) where a store lacks it; stores of different
    geometries are refused (GeometryError): a model is trained for one cell."""
    from model.data import open_store

    metas = []
    for root in roots:
        with open_store(root) as s:
            get = getattr(s, "get_meta_json", None)  # an export carries no store meta
            meta = get(META_KEY) if get else None
        if meta is None:
            return None, f"{root} has no {META_KEY} in its meta (collected before the daemon wrote it; `cell data geometry` adds it)"
        metas.append(CellGeometry.from_meta(meta))
    first = metas[0]
    if any(m.bins != first.bins or m.max_item_height != first.max_item_height for m in metas[1:]):
        raise GeometryError(f"the stores' {META_KEY} differ: train one cell's stores at a time")
    return first, None


def record_poses(roots) -> dict[tuple[str, int], np.ndarray]:
    """Each record's T_base_cam (4 x 4) by (root, id): the training rows do not carry it."""
    from model.data import open_store

    out = {}
    for root in roots:
        with open_store(root) as s:
            out.update({(str(root), int(r["id"])): np.asarray(r["T_base_cam"], float).reshape(4, 4) for r in s.rows(("id", "T_base_cam"))})
    return out


def training_geometry(roots, records: list[dict]) -> tuple[dict | None, dict | None, str | None]:
    """What a training run knows of the cell: (the geometry's meta with the records' camera pose, the native
    camera {fx, fy, ppx, ppy, width, height}, None) for stores that hold `META_KEY`; (None, None, why not) where a
    store lacks it, or where one model cannot hold it: stores of different geometries (a fleet's), records of
    different camera poses (a recalibrated camera) or intrinsics. The run then trains without it, and says why."""
    try:
        geom, why = stores_geometry(roots)
    except GeometryError as exc:
        return None, None, str(exc)
    if geom is None:
        return None, None, why
    if not records:
        return None, None, "no records"
    poses = list(record_poses(roots).values())
    T = poses[0]
    off = max(float(np.abs(p - T).max()) for p in poses)
    if off > 1e-6:
        return None, None, f"the records' camera poses (T_base_cam) differ by up to {off:.3g}: one model holds one camera pose"
    cams = {(*(float(r["intrinsics"][k]) for k in ("fx", "fy", "ppx", "ppy")), int(r["width"]), int(r["height"])) for r in records}
    if len(cams) > 1:
        return None, None, "the records' camera intrinsics differ: one model holds one camera"
    camera = dict(zip(("fx", "fy", "ppx", "ppy", "width", "height"), cams.pop()))
    return CellGeometry(geom.bins, T, geom.max_item_height).to_meta(), camera, None


def masked_depths(geom: CellGeometry, records: list[dict], depths: list[np.ndarray], margin: float = DEFAULT_MARGIN) -> list[np.ndarray]:
    """`plausible` of each record's native depth map (records as model.data.read_records gives them, `depths`
    aligned with them), each with its own camera's maps (computed once per camera)."""
    poses = record_poses(sorted({r["root"] for r in records}))
    cache: dict = {}
    out = []
    for r, d in zip(records, depths, strict=True):
        T = poses[(str(r["root"]), int(r["id"]))]
        intr = r["intrinsics"]
        key = (int(r["width"]), int(r["height"]), *(float(intr[k]) for k in ("fx", "fy", "ppx", "ppy")), T.tobytes())
        if key not in cache:
            cache[key] = frame_maps(geom, {**r, "T_base_cam": T})
        out.append(plausible_np(d, cache[key], margin))
    return out
