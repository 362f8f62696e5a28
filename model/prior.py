"""The physics prior: the sensor depth reduced over the suction cup's footprint.

The tooltip stops where the cup's rim first touches, so the nearest sensed point under the cup's disc
predicts the stop better than the depth at its centre (issue 14). `footprint_min` gives, per pixel, the
minimum of the valid sensor depth over a disc of the cup's radius at that pixel's sensed depth,
`radius_px = fx * cup_radius / z`; holes are ignored, and a pixel whose whole disc is holes is NaN.

Where the centre pixel is itself a hole its radius comes from `fallback_z` (the image's reference depth,
the median of its valid depth); depths nearer than half of that (spurious readings) count as half of it,
which bounds the work. The discs are exact (a pixel's disc holds every offset with dx^2 + dy^2 <= r^2):
the offsets are taken in order of distance, a running minimum grows ring by ring, and each pixel keeps
the running minimum once the ring reaches its radius. That costs one elementwise minimum per offset of the
largest disc (about pi r^2; r is 2-3 px for config/sim.yaml at 128 px, 13-15 px for a RealSense at 640 px),
in torch, so it runs on the training batch's device.

`world_footprint` is the same physics in the base frame, where the cup really moves (issue 24): the arm descends
vertically over the point it aims at, so the rim first touches the highest sensed point whose base-frame x/y lies
within the cup's radius of that point's x/y. The image disc above approximates that neighbourhood by a disc of
pixels at one depth, which is wrong by centimetres beside tall items (a higher point appears shifted in the image,
and a disc of pixels at the floor's depth reaches onto a tall item's top that the cup passes beside). Each pixel's
visible point is back-projected with the camera's pose; the points are binned into a base-frame x/y grid over the
bins (their maximum height per cell), the grid is dilated by the cup's disc, and each pixel reads its visible point's
cell: the tooltip's stop is that height above that x/y, returned as its depth along the optical axis. On the
`standard` preset's consumer store (seed 1, train split, 1,566 pokes) its median |error| against the labels is
1.9 mm against the image disc's 5.1 mm (both from the plausibility-masked sensor; docs/model-recipe.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

PRIORS = ("none", "cup_min_channel", "cup_min_residual", "cup_world_residual", "cup_cross_residual")
# need the cell's geometry: the camera's pose and the bins' extent. cup_cross_residual: the residual over
# `world_crossings`' mean, with its nearest and `world_footprint`'s reading as two more inputs
WORLD_PRIORS = ("cup_world_residual", "cup_cross_residual")  # need the cell's geometry: the camera's pose and the bins' extent
WORLD_MARGIN = 0.05  # m around the bins' footprints that the base-frame footprint covers: the walls' tops
MIN_DEPTH_FRACTION = 0.5  # depths below this fraction of the reference count as this fraction (radius bound)


def _rings(max_r2: int) -> list[tuple[int, list[tuple[int, int]]]]:
    """The integer offsets with 0 < dx^2 + dy^2 <= max_r2, grouped by dx^2 + dy^2 in increasing order."""
    r = math.isqrt(max_r2)
    groups: dict[int, list[tuple[int, int]]] = {}
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            n = dx * dx + dy * dy
            if 0 < n <= max_r2:
                groups.setdefault(n, []).append((dy, dx))
    return sorted(groups.items())


def footprint_radius_px(z: torch.Tensor, fx_px: float, cup_radius: float) -> torch.Tensor:
    """The cup's radius in pixels at depth `z` (m) for a focal length of `fx_px` pixels."""
    return fx_px * cup_radius / z


@torch.no_grad()
def footprint_min(depth: torch.Tensor, fx_px: float, cup_radius: float = 0.017,
                  fallback_z: torch.Tensor | None = None) -> torch.Tensor:
    """(B,1,H,W) sensor depth in metres (NaN, 0 or negative = hole) -> (B,1,H,W): the minimum valid depth
    over the cup's disc around each pixel, NaN where the disc holds no valid pixel. `fallback_z` (B,) m:
    the depth that sets the radius where the centre pixel is a hole (default: the image's valid median)."""
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
    if not fx_px > 0 or not cup_radius > 0:
        raise ValueError(f"fx_px and cup_radius must be > 0 (got {fx_px}, {cup_radius})")
    d = depth.float()
    b, _, h, w = d.shape
    valid = torch.isfinite(d) & (d > 0)
    if fallback_z is None:
        fallback_z = torch.nanmedian(torch.where(valid, d, torch.nan).flatten(1), dim=1).values
    fb = fallback_z.float().to(d.device).expand(b).view(b, 1, 1, 1)
    fb = torch.where(torch.isfinite(fb) & (fb > 0), fb, torch.nan)
    z_centre = torch.where(valid, d, fb)
    z_centre = torch.maximum(z_centre, MIN_DEPTH_FRACTION * fb)  # NaN where there is no depth at all
    r2 = footprint_radius_px(z_centre, fx_px, cup_radius) ** 2
    r2 = torch.nan_to_num(r2, nan=0.0)
    top = float(r2.max()) if r2.numel() else 0.0
    max_r2 = int(math.floor(top + 1e-6))
    low = float(r2.min()) if r2.numel() else 0.0
    inf = torch.tensor(float("inf"), device=d.device)
    dv = torch.where(valid, d, inf)
    run = dv.clone()
    out = run.clone()
    if max_r2 >= 1:
        rmax = math.isqrt(max_r2)
        padded = F.pad(dv, (rmax, rmax, rmax, rmax), value=float("inf"))
        rings = _rings(max_r2)
        for i, (n, offsets) in enumerate(rings):
            for dy, dx in offsets:
                torch.minimum(run, padded[:, :, rmax + dy:rmax + dy + h, rmax + dx:rmax + dx + w], out=run)
            nxt = rings[i + 1][0] if i + 1 < len(rings) else None
            if nxt is None or nxt > low:  # below the smallest radius every pixel takes the later rings anyway
                out = torch.where(r2 >= n, run, out)
    return torch.where(torch.isinf(out), torch.nan, out)


def footprint_min_np(depth: np.ndarray, fx_px: float, cup_radius: float = 0.017) -> np.ndarray:
    """`footprint_min` of one (H,W) depth map (metres, NaN/0 holes) as a float32 numpy array."""
    t = torch.from_numpy(np.asarray(depth, np.float32))[None, None]
    return footprint_min(t, fx_px, cup_radius)[0, 0].numpy()


def bins_extent(bins, margin: float) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1) m in the base frame: the bins' footprints (model.geometry.BinBox, any yaw) grown by `margin`."""
    xs, ys = [], []
    for b in bins:
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                lx, ly = sx * b.hx, sy * b.hy
                xs.append(b.cx + c * lx - s * ly)
                ys.append(b.cy + s * lx + c * ly)
    return min(xs) - margin, max(xs) + margin, min(ys) - margin, max(ys) + margin


@torch.no_grad()
def world_footprint(depth: torch.Tensor, ray_x: torch.Tensor, ray_y: torch.Tensor, T_base_cam, cup_radius: float,
                    extent: tuple[float, float, float, float], fallback_z: torch.Tensor, cell: float | None = None,
                    blur: float = 0.0) -> torch.Tensor:
    """(B,1,H,W) sensor depth (m, NaN/0 holes) -> (B,1,H,W): for each pixel, the depth along the optical axis of
    the tooltip's stop when the cup descends vertically (base -z) over the pixel's visible point: the highest
    valid point whose base x/y lies within `cup_radius` of that point's x/y. `ray_x`, `ray_y` (1 or B,1,H,W): each
    pixel's (u - ppx)/fx and (v - ppy)/fy at native intrinsics (model.geometry's maps, so crops and flips keep
    their rays); `T_base_cam` 4 x 4; `extent` (x0, x1, y0, y1) the base-frame region that holds every surface the cup
    can touch (`bins_extent`); a hole's point is its ray at `fallback_z` (B,) m. NaN where no valid point lies
    within the radius or the point is outside `extent`. `cell` (m, default radius / 5) is the grid's pitch: the
    neighbourhood is exact to about 0.7 cell."""
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B, 1, H, W), got {tuple(depth.shape)}")
    if not cup_radius > 0:
        raise ValueError(f"cup_radius must be > 0 (got {cup_radius})")
    X, Y, Z, valid, tall, flat, inside, T, (x0, y0, cell, gx, gy) = _height_grid(depth, ray_x, ray_y, T_base_cam, cup_radius,
                                                                           extent, fallback_z, cell)
    R, o = T[:3, :3], T[:3, 3]
    if blur > 0:
        top = _expected_top(tall, X, Y, Z, valid, x0, y0, cell, gx, gy, blur)
        inside = torch.isfinite(top)
    else:
        top = torch.where(inside, tall.flatten()[flat], -math.inf)
        top = torch.maximum(top, torch.where(valid, Z, -math.inf))  # its own point, whatever the binning
    z_cam = R[0, 2] * (X - o[0]) + R[1, 2] * (Y - o[1]) + R[2, 2] * (top - o[2])
    return torch.where(torch.isfinite(top) & inside, z_cam, torch.nan)



def _height_grid(depth, ray_x, ray_y, T_base_cam, cup_radius, extent, fallback_z, cell):
    """Each pixel's visible point (X, Y, Z in the base frame; a hole's at `fallback_z`), and the base-frame x/y grid of
    the highest valid point per cell dilated by the cup's disc (`tall`, (B,1,gy,gx), -inf where nothing lies within
    the radius), with each pixel's flat cell index and whether its point lies on the grid."""
    d = depth.float()
    b, _, h, w = d.shape
    dev = d.device
    valid = torch.isfinite(d) & (d > 0)
    fb = fallback_z.float().to(dev).expand(b).view(b, 1, 1, 1)
    dd = torch.where(valid, d, fb)
    T = torch.as_tensor(np.asarray(T_base_cam, np.float64), dtype=torch.float32, device=dev)
    R, o = T[:3, :3], T[:3, 3]
    rx, ry = ray_x.float().to(dev).expand(b, 1, h, w), ray_y.float().to(dev).expand(b, 1, h, w)
    X = o[0] + dd * (R[0, 0] * rx + R[0, 1] * ry + R[0, 2])
    Y = o[1] + dd * (R[1, 0] * rx + R[1, 1] * ry + R[1, 2])
    Z = o[2] + dd * (R[2, 0] * rx + R[2, 1] * ry + R[2, 2])
    x0, x1, y0, y1 = (float(e) for e in extent)
    cell = float(cell or cup_radius / 5.0)
    gx, gy = int(math.ceil((x1 - x0) / cell)), int(math.ceil((y1 - y0) / cell))
    ix = torch.floor((X - x0) / cell).nan_to_num(-1).long()
    iy = torch.floor((Y - y0) / cell).nan_to_num(-1).long()
    inside = (ix >= 0) & (ix < gx) & (iy >= 0) & (iy < gy)
    flat = (torch.arange(b, device=dev).view(b, 1, 1, 1) * gy + iy.clamp(0, gy - 1)) * gx + ix.clamp(0, gx - 1)
    src = valid & inside & torch.isfinite(Z)
    grid = torch.full((b * gy * gx,), -math.inf, device=dev)
    grid.scatter_reduce_(0, flat[src], Z[src], reduce="amax")
    grid = grid.view(b, 1, gy, gx)
    k = int(math.floor(cup_radius / cell))
    padded = F.pad(grid, (k, k, k, k), value=-math.inf)
    tall = grid.clone()
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            if (dx * dx + dy * dy) * cell * cell <= cup_radius * cup_radius and (dx or dy):
                torch.maximum(tall, padded[:, :, k + dy:k + dy + gy, k + dx:k + dx + gx], out=tall)
    return X, Y, Z, valid, tall, flat, inside, T, (x0, y0, cell, gx, gy)


def _expected_top(tall, X, Y, Z, valid, x0, y0, cell, gx, gy, blur):
    """The mean of the dilated height grid over a Gaussian (sigma `blur` m) of x/y offsets around each point:
    the expected first touch when where the cup lands is known to about `blur` (the MSE-optimal reading where
    the rim may or may not catch an edge). Offsets whose cell is empty count as the point's own height."""
    b = X.shape[0]
    k = max(1, int(math.ceil(2 * blur / cell)))
    acc = torch.zeros_like(X)
    wsum = 0.0
    own = torch.where(valid, Z, -math.inf)
    bi = torch.arange(b, device=X.device).view(b, 1, 1, 1)
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            wgt = math.exp(-0.5 * ((dx * cell) ** 2 + (dy * cell) ** 2) / blur ** 2)
            ix = torch.floor((X + dx * cell - x0) / cell).nan_to_num(-1).long()
            iy = torch.floor((Y + dy * cell - y0) / cell).nan_to_num(-1).long()
            ok = (ix >= 0) & (ix < gx) & (iy >= 0) & (iy < gy)
            flat = (bi * gy + iy.clamp(0, gy - 1)) * gx + ix.clamp(0, gx - 1)
            h = torch.where(ok, tall.flatten()[flat], -math.inf)
            h = torch.where(torch.isfinite(h), h, own)
            acc = acc + wgt * h
            wsum += wgt
    return acc / wsum


@torch.no_grad()
def world_crossings(depth: torch.Tensor, ray_x: torch.Tensor, ray_y: torch.Tensor, T_base_cam, cup_radius: float,
                    extent: tuple[float, float, float, float], fallback_z: torch.Tensor,
                    cell: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,1,H,W) sensor depth -> (nearest, mean), each (B,1,H,W) m along the optical axis, NaN where none: the stops
    consistent with a contact seen at each pixel. The label's pixel is where the tooltip stopped, projected: a cup
    whose rim caught a taller neighbour stopped above a lower surface, so the pixel's own visible point (what
    `world_footprint` reads) is not where the cup was. Every base-frame x/y whose stop (the dilated height grid's top)
    projects onto the pixel is such a contact; the dilated tops are rendered into the image, keeping the nearest
    (a z-buffer) and the mean over all of them (each x/y cell of the grid one vote: a cell's size in the image barely
    changes over a bin's depth, so this is about the mean over the consistent stops, the MSE-optimal reading when
    each is as likely). Holes get their values from the points around them. Arguments as `world_footprint`'s; the
    input's pixel grid is read off `ray_x`/`ray_y` (linear in the column and row, whichever crop, flip or scale)."""
    X, Y, Z, valid, tall, _, _, T, (x0, y0, cell, gx, gy) = _height_grid(depth, ray_x, ray_y, T_base_cam, cup_radius,
                                                                       extent, fallback_z, cell)
    b, _, h, w = depth.shape
    dev = tall.device
    R, o = T[:3, :3], T[:3, 3]
    rx, ry = ray_x.float().to(dev).expand(b, 1, h, w), ray_y.float().to(dev).expand(b, 1, h, w)
    # the input's pixel grid: column c has ray_x = ax + c * sx, row r has ray_y = ay + r * sy
    ax, ay = rx[:, 0, 0, 0], ry[:, 0, 0, 0]
    sx = (rx[:, 0, 0, -1] - ax) / max(w - 1, 1)
    sy = (ry[:, 0, -1, 0] - ay) / max(h - 1, 1)
    xs = x0 + (torch.arange(gx, device=dev, dtype=torch.float32) + 0.5) * cell
    ys = y0 + (torch.arange(gy, device=dev, dtype=torch.float32) + 0.5) * cell
    cy, cx = torch.meshgrid(ys, xs, indexing="ij")
    top = tall[:, 0]  # (B, gy, gx)
    ok = torch.isfinite(top)
    px, py, pz = cx - o[0], cy - o[1], top - o[2]  # the camera frame: R^T (p - o)
    zc = R[0, 2] * px + R[1, 2] * py + R[2, 2] * pz
    xc = (R[0, 0] * px + R[1, 0] * py + R[2, 0] * pz) / zc
    yc = (R[0, 1] * px + R[1, 1] * py + R[2, 1] * pz) / zc
    col = torch.round((xc - ax.view(b, 1, 1)) / sx.view(b, 1, 1))
    row = torch.round((yc - ay.view(b, 1, 1)) / sy.view(b, 1, 1))
    ok = ok & (zc > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    idx = (torch.arange(b, device=dev).view(b, 1, 1) * h + row.nan_to_num(0).long().clamp(0, h - 1)) * w + \
        col.nan_to_num(0).long().clamp(0, w - 1)
    near = torch.full((b * h * w,), math.inf, device=dev)
    near.scatter_reduce_(0, idx[ok], zc[ok], reduce="amin")
    tot = torch.zeros(b * h * w, device=dev).index_add_(0, idx[ok], zc[ok])
    cnt = torch.zeros(b * h * w, device=dev).index_add_(0, idx[ok], torch.ones_like(zc[ok]))
    near = torch.where(torch.isfinite(near), near, torch.nan).view(b, 1, h, w)
    mean = torch.where(cnt > 0, tot / cnt.clamp(min=1), torch.nan).view(b, 1, h, w)
    return near, mean
