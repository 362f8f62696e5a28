"""Synthetic pokes for tests and benchmarks while (or where) the simulated cell is not used.

This is NOT the MuJoCo cell: a camera looks straight down at a slightly tilted bin floor with
non-overlapping boxes on it, drawn as flat-shaded rectangles. Each item type has a fixed height and a
recognisable colour, and an optical class that decides what the "structured-light sensor" reports:
- `opaque`: the true depth plus a global bias and depth-dependent noise;
- `transparent`: the floor *through* the item (the error is the item's height), with some holes;
- `dark` (black or shiny): mostly holes, the rest scattered by a few centimetres.
Every item also casts a 1-2 px shadow of holes, and 2 % of pixels drop out at random. A poke goes to a
random pixel inside the bin; its label is the true depth there plus the cup's compression noise; it
succeeds on an item's flat top away from the edges (90 %) and fails on the floor or an edge.
`adversarial=True` draws mostly transparent and dark items (the paper's adversarial set).
"""

from __future__ import annotations

import uuid

import numpy as np

# name: (height m, rgb colour, optical class)
ITEMS = {
    "cereal_box": (0.060, (200, 60, 40), "opaque"),
    "soap": (0.030, (60, 160, 70), "opaque"),
    "book": (0.025, (50, 70, 170), "opaque"),
    "mug": (0.080, (220, 200, 60), "opaque"),
    "water_bottle": (0.070, (190, 215, 230), "transparent"),
    "clear_tub": (0.045, (215, 225, 205), "transparent"),
    "cling_tray": (0.030, (230, 200, 225), "transparent"),
    "black_can": (0.090, (25, 25, 30), "dark"),
    "foil_pack": (0.040, (150, 150, 160), "dark"),
}
ADVERSARIAL = ("water_bottle", "clear_tub", "cling_tray", "black_can", "foil_pack", "soap")
CONSUMER = ("cereal_box", "soap", "book", "mug", "water_bottle", "black_can")
CAMERA_HEIGHT = 0.90  # m above the floor


def render_scene(rng: np.random.Generator, width: int = 64, height: int = 64, adversarial: bool = True,
                 n_items: tuple[int, int] = (2, 5)) -> dict:
    """One scene: rgb (uint8), gt depth, sensor depth (NaN holes), gt_seg (item index or -1), items."""
    names = ADVERSARIAL if adversarial else CONSUMER
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    tilt = rng.uniform(-0.01, 0.01, 2)
    floor = CAMERA_HEIGHT + tilt[0] * (uu / width - 0.5) + tilt[1] * (vv / height - 0.5)
    gt = floor.copy()
    seg = -np.ones((height, width), np.int16)
    light = rng.uniform(0.8, 1.15)
    rgb = np.empty((height, width, 3))
    rgb[:] = np.array([120, 95, 70]) * light
    rgb += rng.normal(0, 6, rgb.shape)
    rim = max(2, width // 12)
    inner = np.zeros((height, width), bool)
    inner[rim:-rim, rim:-rim] = True
    gt[~inner] = CAMERA_HEIGHT - 0.12  # the bin's rim
    rgb[~inner] = np.array([90, 90, 95]) * light
    items, optical = [], {}
    for _ in range(rng.integers(n_items[0], n_items[1] + 1)):
        name = names[rng.integers(len(names))]
        h_item, colour, cls = ITEMS[name]
        for _try in range(20):  # non-overlapping placement
            w_i, h_i = (rng.uniform(0.2, 0.4, 2) * (width, height)).astype(int) + 2
            u0, v0 = rng.integers(rim, width - rim - w_i), rng.integers(rim, height - rim - h_i)
            box = (slice(v0, v0 + h_i), slice(u0, u0 + w_i))
            if (seg[box] < 0).all():
                break
        else:
            continue
        k = len(items)
        seg[box] = k
        gt[box] = floor[box] - h_item
        shade = np.linspace(1.05, 0.9, w_i)[None, :, None]
        rgb[box] = np.array(colour) * light * shade + rng.normal(0, 4, (h_i, w_i, 3))
        if cls == "transparent":  # a highlight stripe and the floor faintly showing through
            rgb[v0:v0 + h_i, u0 + w_i // 3] = 250
        items.append(name)
        optical[k] = cls
    sensor = gt + 0.004 + rng.normal(0, 0.002, gt.shape) * (gt / CAMERA_HEIGHT) ** 2
    for k, cls in optical.items():
        m = seg == k
        if cls == "transparent":
            sensor[m] = floor[m] + rng.normal(0, 0.002, m.sum())
            sensor[m & (rng.random(gt.shape) < 0.3)] = np.nan
        elif cls == "dark":
            sensor[m] += rng.uniform(-0.03, 0.03, m.sum())
            sensor[m & (rng.random(gt.shape) < 0.7)] = np.nan
        cols = np.where(m.any(0))[0]  # shadow right of the item, as a projector beside the camera casts
        rows = np.where(m.any(1))[0]
        s = slice(cols[-1] + 1, min(cols[-1] + 1 + rng.integers(1, 3), width))
        sensor[rows[0]:rows[-1] + 1, s] = np.nan
    sensor[rng.random(gt.shape) < 0.02] = np.nan
    return {"rgb": np.clip(rgb, 0, 255).astype(np.uint8), "gt_depth": gt.astype(np.float32),
            "depth": sensor.astype(np.float32), "gt_seg": seg, "items": items, "optical": optical,
            "inner": inner}


def poke(rng: np.random.Generator, scene: dict) -> dict:
    """A random poke inside the bin: pixel, label, success."""
    inner, seg, gt = scene["inner"], scene["gt_seg"], scene["gt_depth"]
    vs, us = np.nonzero(inner)
    i = rng.integers(len(us))
    u, v = us[i] + rng.uniform(-0.5, 0.5), vs[i] + rng.uniform(-0.5, 0.5)
    c, r = int(round(u)), int(round(v))
    c, r = min(max(c, 0), gt.shape[1] - 1), min(max(r, 0), gt.shape[0] - 1)
    k = int(seg[r, c])
    win = seg[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2]
    flat = k >= 0 and (win == k).all()
    y = int(flat and rng.random() < 0.9)
    z_true = float(gt[r, c])
    return {"u": float(u), "v": float(v), "y": y, "z_true": z_true, "item": k,
            "z_cam": z_true + float(rng.normal(0, 0.001))}


def synthetic_records(n: int, width: int = 64, height: int = 64, adversarial: bool = True, seed: int = 0,
                      pokes_per_episode: int = 20):
    """Yield `(meta, rgb, depth, gt_depth, gt_seg)` for `Store.append`, one fresh scene per poke."""
    rng = np.random.default_rng(seed)
    f = 1.05 * width
    intr = {"width": width, "height": height, "fx": f, "fy": f, "ppx": (width - 1) / 2, "ppy": (height - 1) / 2,
            "model": "none", "coeffs": [0, 0, 0, 0, 0]}
    T = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, CAMERA_HEIGHT], [0, 0, 0, 1]]  # looking straight down
    for i in range(n):
        sc = render_scene(rng, width, height, adversarial)
        p = poke(rng, sc)
        x = (p["u"] - intr["ppx"]) / f * p["z_cam"]
        yc = (p["v"] - intr["ppy"]) / f * p["z_cam"]
        contact = [x, -yc, CAMERA_HEIGHT - p["z_cam"]]
        item = sc["items"][p["item"]] if p["item"] >= 0 else None
        meta = {"uid": uuid.UUID(int=int(rng.integers(2**63)) << 64 | i).hex, "episode": i // pokes_per_episode,
                "bin": "A", "intrinsics": intr, "T_base_cam": T, "cmd_u": p["u"], "cmd_v": p["v"],
                "g_u": p["u"], "g_v": p["v"], "y": p["y"], "z": contact[2], "z_cam": p["z_cam"],
                "contact": contact, "q": [0.0] * 6, "force": 0.0 if p["y"] else 15.0,
                "vacuum": 0.9 if p["y"] else 0.1, "reason": "vacuum_seal" if p["y"] else "force",
                "gt_z_cam": p["z_true"],
                "extra": {"synthetic": True, "item": item,
                          "optical": sc["optical"].get(p["item"], "floor")}}
        yield meta, sc["rgb"], sc["depth"], sc["gt_depth"], sc["gt_seg"]


def write_synthetic_store(store, n: int, **kwargs) -> int:
    """Append `n` synthetic pokes to an open store (anything with `append(meta, rgb, depth, gt_depth,
    gt_seg)`, e.g. `store.Store`). Returns the number written."""
    for meta, rgb, depth, gt, seg in synthetic_records(n, **kwargs):
        store.append(meta, rgb, depth, gt_depth=gt, gt_seg=seg)
    return n


def synthetic_geometry(width: int):
    """The cell geometry (model.geometry.CellGeometry) of the synthetic scenes at `width` x `width` px: the
    camera straight down 0.9 m over the bin's floor centre, whose inner pixels [rim, width - rim) at fx = 1.05
    width are the footprint at floor level; rim 0.12 m; items up to 0.09 m, so a max item height of 0.2 m."""
    from model.geometry import BinBox, CellGeometry

    rim = max(2, width // 12)
    half = (width / 2 - rim) / (1.05 * width) * CAMERA_HEIGHT
    T = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, CAMERA_HEIGHT], [0, 0, 0, 1]], float)
    return CellGeometry({"A": BinBox(0.0, 0.0, half, half, 0.0, 0.0, 0.12)}, T, 0.2)
