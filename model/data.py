"""Reading pokes from one or more dataset stores for training, read-only, through `store` (docs/store.md).

A sample is one record at the training resolution:
  rgb (3,h,w) uint8, depth (1,h,w) float32 m (NaN = hole), g (2,) normalised grasp pixel,
  z (m, the label `z_cam`), y (0/1), sensor (m, the raw sensor at g, see `sensor_at`), gt (m or NaN).
The grasp pixel is kept in normalised coordinates `x = 2 (u + 0.5) / W - 1` (and `y` from `v`, `H`), which
do not change when the image is resized and simply change sign when it is flipped.

The training size keeps the first record's aspect ratio: width `image_size`, height in proportion (the
network pads to its stride itself). Depth is resized by normalised convolution (holes do not bleed in; a pixel stays a hole when less
than half its footprint was valid). Records with no contact (`reason` in `exclude_reasons`) or no label
are left out: their `z_cam` is where the descent gave up, not a surface.
"""

from __future__ import annotations

import math
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from store import StoreError, StoreReader, connect_readonly, read_frame
from store.splits import split_of, val_by_episode

DEFAULT_EXCLUDE = ("travel_limit", "timeout")
_COLUMNS = ("id", "uid", "episode", "split", "width", "height", "g_u", "g_v", "y", "z_cam", "gt_z_cam", "frame_file",
            "reason", "intrinsics")


class DataError(ValueError):
    """A store that cannot be read for training; the message names the directory and the problem."""


def connect_ro(root: Path) -> sqlite3.Connection:
    """A read-only connection to a store's database (`store.connect_readonly`)."""
    try:
        return connect_readonly(root)
    except StoreError as exc:
        raise DataError(str(exc)) from None


def open_store(root: str | Path) -> StoreReader:
    """A store, or an export of one (`model.export`: LeRobot or plain Parquet), read-only; both give the
    same rows, so training on either is the same."""
    from model.export import ExportError, ExportReader, export_format

    try:
        return ExportReader.open(root) if export_format(root) else StoreReader.open(root)
    except (StoreError, ExportError) as exc:
        raise DataError(str(exc)) from None


@dataclass(frozen=True)
class StoreSnapshot:
    """What a training run saw of one store: its path, the highest record id, the records used."""

    path: str
    max_id: int
    records: int
    train: int
    test: int
    val: int = 0
    val_by: str = "poke"  # how the validation split was carved: "episode" or "poke" (see `split_of`)

    def to_dict(self) -> dict:
        return dict(path=self.path, max_id=self.max_id, records=self.records, train=self.train, test=self.test,
                    val=self.val, val_by=self.val_by)


def store_max_id(root: str | Path) -> int:
    with open_store(root) as store:
        return int(store.last_id())


# ------------------------------------------------------------------------------------------ splits
# The split rules (test as stored, validation carved at read time) are the store's: store/splits.py.
SPLITS = ("train", "val", "test", "trainval")  # trainval: the stored train split, validation included


def _read_split(root: str | Path, split: str | None, max_id: int | None, exclude_reasons) -> tuple[list[dict], str]:
    """`read_records` and how the store's validation split was carved ("episode" or "poke")."""
    if split is not None and split not in SPLITS:
        raise DataError(f"split {split!r}: must be one of {', '.join(SPLITS)}")
    root = Path(root)
    stored = split if split in (None, "test") else "train"
    with open_store(root) as store:
        try:
            rows = store.rows(_COLUMNS, split=stored, max_id=max_id, labelled=True,
                              exclude_reasons=tuple(exclude_reasons or ()))
        except sqlite3.DatabaseError as exc:
            raise DataError(f"{root}: cannot read the records table ({exc})") from None
    recs = [dict(r, root=str(root), stored_split=r["split"]) for r in rows if math.isfinite(r["z_cam"])]
    by_episode = val_by_episode(recs)
    for r in recs:
        r["split"] = split_of(r, by_episode)
    if split in ("train", "val"):
        recs = [r for r in recs if r["split"] == split]
    return recs, "episode" if by_episode else "poke"


def read_records(root: str | Path, split: str | None = None, max_id: int | None = None,
                 exclude_reasons=DEFAULT_EXCLUDE) -> list[dict]:
    """The usable records of a store (ordered by id) in one of SPLITS (None: all), each a dict with `root`
    added, `split` its split as read (`split_of`) and `stored_split` the store's."""
    return _read_split(root, split, max_id, exclude_reasons)[0]


def split_counts(root: str | Path, exclude_reasons=DEFAULT_EXCLUDE) -> dict:
    """How training reads a store: usable pokes per split (train, val, test) and how validation was carved."""
    recs, by = _read_split(root, None, None, exclude_reasons)
    counts = {s: sum(r["split"] == s for r in recs) for s in ("train", "val", "test")}
    return {**counts, "val_by": by, "excluded_reasons": list(exclude_reasons or ())}


# ---------------------------------------------------------------------------------------- geometry
def normalise_pixels(u, v, width: int, height: int) -> tuple:
    return 2.0 * (np.asarray(u) + 0.5) / width - 1.0, 2.0 * (np.asarray(v) + 0.5) / height - 1.0


def train_size(width: int, height: int, image_size: int) -> tuple[int, int]:
    """(h, w) at which a width x height camera is trained and served."""
    return max(8, int(round(image_size * height / width))), int(image_size)


def resize_rgb(rgb: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B,3,H,W) uint8 -> (B,3,h,w) uint8, antialiased."""
    if tuple(rgb.shape[-2:]) == tuple(size):
        return rgb
    out = F.interpolate(rgb.float(), size=size, mode="bilinear", antialias=True, align_corners=False)
    return out.round_().clamp_(0, 255).to(torch.uint8)


def resize_depth(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B,1,H,W) metres with NaN/0 holes -> (B,1,h,w), holes kept as NaN (normalised convolution)."""
    if tuple(depth.shape[-2:]) == tuple(size):
        return torch.where(depth > 0, depth, torch.nan)  # 0 and NaN both become NaN
    valid = (depth > 0) & torch.isfinite(depth)
    d0 = torch.where(valid, depth, 0.0)
    kw = dict(size=size, mode="bilinear", antialias=True, align_corners=False)
    num = F.interpolate(d0, **kw)
    den = F.interpolate(valid.float(), **kw)
    return torch.where(den > 0.5, num / den.clamp(min=1e-6), torch.nan)


def sensor_at(depth: np.ndarray, u: float, v: float, max_radius: int = 8) -> float:
    """The raw sensor at pixel (u, v): the nearest pixel's depth, or where that is a hole the mean of
    the valid pixels on the nearest ring (Chebyshev distance) that has any; NaN if none within reach."""
    h, w = depth.shape
    c, r = min(max(int(round(u)), 0), w - 1), min(max(int(round(v)), 0), h - 1)
    for rad in range(max_radius + 1):
        win = depth[max(r - rad, 0):r + rad + 1, max(c - rad, 0):c + rad + 1]
        ok = np.isfinite(win) & (win > 0)
        if ok.any():
            return float(win[ok].mean())
    return float("nan")


def load_frame(record: dict) -> tuple[np.ndarray, np.ndarray]:
    from model.export import ExportError, is_frame_locator
    from model.export import read_frame as read_export_frame

    path = Path(record["root"]) / record["frame_file"]
    try:
        if is_frame_locator(record["frame_file"]):  # a row of an export's data file
            arrays = read_export_frame(record["root"], record["frame_file"])
        else:
            arrays = read_frame(record["root"], record["frame_file"], keys=("rgb", "depth"))
        return arrays["rgb"], arrays["depth"]
    except (OSError, KeyError, ValueError, StoreError, ExportError) as exc:  # StoreError: not a regular file in the store
        raise DataError(f"record {record['uid']} of {record['root']}: cannot read frame {path} ({exc})") from None


# ----------------------------------------------------------------------------------------- dataset
class PokeDataset(Dataset):
    """The pokes of a split across several stores (a fleet), resized to one training size."""

    def __init__(self, roots, split: str | None, image_size: int | None = 64, max_ids: dict | None = None,
                 exclude_reasons=DEFAULT_EXCLUDE, size: tuple[int, int] | None = None):
        self.roots = [str(Path(r)) for r in ([roots] if isinstance(roots, (str, Path)) else roots)]
        if not self.roots:
            raise DataError("no dataset store given")
        self.max_ids = {r: (max_ids or {}).get(r, store_max_id(r)) for r in self.roots}
        self.split, self.records, self.val_by = split, [], {}
        for r in self.roots:
            recs, self.val_by[r] = _read_split(r, split, self.max_ids[r], exclude_reasons)
            self.records += recs
        if size is None and self.records:
            size = train_size(self.records[0]["width"], self.records[0]["height"], image_size or self.records[0]["width"])
        self.size = size

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> dict:
        rec = self.records[i]
        rgb, depth = load_frame(rec)
        if rgb.shape[:2] != depth.shape or rgb.shape[:2] != (rec["height"], rec["width"]):
            raise DataError(f"record {rec['uid']}: frame is {rgb.shape}/{depth.shape}, "
                            f"the row says {rec['height']}x{rec['width']}")
        gx, gy = normalise_pixels(rec["g_u"], rec["g_v"], rec["width"], rec["height"])
        t_rgb = resize_rgb(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None], self.size)[0]
        t_d = resize_depth(torch.from_numpy(depth.astype(np.float32))[None, None], self.size)[0]
        gt = rec["gt_z_cam"]
        return {"rgb": t_rgb, "depth": t_d, "g": torch.tensor([gx, gy], dtype=torch.float32),
                "z": torch.tensor(rec["z_cam"], dtype=torch.float32),
                "y": torch.tensor(float(rec["y"]), dtype=torch.float32),
                "sensor": torch.tensor(sensor_at(depth, rec["g_u"], rec["g_v"]), dtype=torch.float32),
                "gt": torch.tensor(float("nan") if gt is None else gt, dtype=torch.float32),
                "index": torch.tensor(i)}

    def snapshots(self) -> list[StoreSnapshot]:
        out = []
        for r in self.roots:
            mine = [x for x in self.records if x["root"] == r]
            out.append(StoreSnapshot(r, self.max_ids[r], len(mine), sum(x["split"] == "train" for x in mine),
                                     sum(x["split"] == "test" for x in mine), sum(x["split"] == "val" for x in mine),
                                     self.val_by[r]))
        return out


def loader(ds: Dataset, batch_size: int, shuffle: bool = False, num_workers: int = 0, sampler=None,
           drop_last: bool = False) -> DataLoader:
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle and sampler is None, sampler=sampler,
                      num_workers=num_workers, drop_last=drop_last, persistent_workers=num_workers > 0,
                      pin_memory=torch.cuda.is_available())


# ------------------------------------------------------------------------------ in-memory fast path
class TensorSet:
    """A whole dataset decoded and stacked in memory (optionally on the GPU): batches are slices, so the
    data path costs next to nothing. `from_dataset` decodes with `num_workers` processes."""

    KEYS = ("rgb", "depth", "g", "z", "y", "sensor", "gt", "index")

    def __init__(self, tensors: dict[str, torch.Tensor]):
        self.t = tensors

    @classmethod
    def from_dataset(cls, ds: Dataset, num_workers: int = 0, batch_size: int = 64) -> TensorSet:
        parts = {k: [] for k in cls.KEYS}
        for batch in DataLoader(ds, batch_size=batch_size, num_workers=num_workers):
            for k in cls.KEYS:
                parts[k].append(batch[k])
        return cls({k: torch.cat(v) for k, v in parts.items()})

    def __len__(self) -> int:
        return len(self.t["z"])

    def to(self, device) -> TensorSet:
        return TensorSet({k: v.to(device) for k, v in self.t.items()})

    def batches(self, indices: torch.Tensor, batch_size: int, drop_last: bool = False):
        n = len(indices)
        stop = n - n % batch_size if drop_last and n >= batch_size else n
        for s in range(0, stop, batch_size):
            idx = indices[s:s + batch_size].to(self.t["z"].device)
            yield {k: v[idx] for k, v in self.t.items()}


def epoch_indices(n: int, epoch: int, seed: int, rank: int = 0, world: int = 1, shuffle: bool = True):
    """This rank's sample order for an epoch: like DistributedSampler (same permutation on every rank,
    padded to a multiple of `world`, then strided), so every rank runs the same number of batches."""
    if shuffle:
        g = torch.Generator().manual_seed(seed * 100003 + epoch)
        perm = torch.randperm(n, generator=g)
    else:
        perm = torch.arange(n)
    total = math.ceil(n / world) * world
    if total > n:
        perm = torch.cat([perm, perm[: total - n]])
    return perm[rank:total:world]


# ------------------------------------------------------------------------------------ augmentation
def augment(batch: dict, gen: torch.Generator, flips: bool = True, jitter: float = 0.2) -> dict:
    """Geometry-consistent augmentation of a batch, per sample, on the batch's device: horizontal and
    vertical flips move `g` with the image (a flip negates its normalised coordinate); brightness,
    contrast and saturation jitter touch RGB only. Returns a new dict with float RGB in [0, 1]."""
    rgb, depth, g = batch["rgb"], batch["depth"], batch["g"]
    b, dev = rgb.shape[0], rgb.device
    x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
    g = g.clone()
    flipped = torch.zeros(b, 2, dtype=torch.bool, device=dev)
    if flips:
        for axis, col in ((-1, 0), (-2, 1)):
            m = (torch.rand(b, generator=gen) < 0.5).to(dev)
            mm = m.view(b, 1, 1, 1)
            x = torch.where(mm, x.flip(axis), x)
            depth = torch.where(mm, depth.flip(axis), depth)
            g[:, col] = torch.where(m, -g[:, col], g[:, col])
            flipped[:, col] = m
    if jitter:
        f = (1 + jitter * (2 * torch.rand(3, b, 1, 1, 1, generator=gen) - 1)).to(dev)
        x = x * f[0]
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * f[1] + mean
        gray = (0.299 * x[:, :1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:]).expand_as(x)
        x = ((x - gray) * f[2] + gray).clamp(0, 1)
    out = dict(batch)
    out.update(rgb=x, depth=depth, g=g, flip=flipped)  # flip (B, 2): (horizontal, vertical), for the geometry's maps
    return out


# --------------------------------------------------------------------------- crops at native resolution
# Training on a crop around the poked pixel g costs a fraction of a whole frame, and the fully convolutional
# network computes the same output at g from a crop as from the frame when the crop reaches past g's receptive
# field (tests/test_model_crops.py measures how close). Three choices keep the two alike:
# - the crop is normalised by its whole frame's depth reference (`ref`, the valid median; DbPNet.forward);
# - its origin is a multiple of `align` (the network's deepest stride, 32) where it can be, so the crop's
#   pixels meet the stride-32 grid as the frame's do;
# - it stays inside the frame (pushed back from the borders rather than padded): where g is near a border, the
#   crop's border is then the frame's border, as in the whole-frame forward. A frame smaller than the crop
#   along an axis is taken whole along that axis.
# Jitter: the origin is drawn among the allowed ones that leave g at least `margin` (a quarter crop) from the
# crop's borders, so g is not always at the centre (64 px crops have one such aligned origin: g's place in the
# crop then follows its place on the stride grid, poke to poke; larger crops have two or more to draw from).
# Caveat (tests/test_model_crops.py): a network trained on small crops learns their padding at the deep levels
# and does worse on whole frames than on crops; a crop must be several stride-32 cells across.
def valid_median(depth: torch.Tensor) -> torch.Tensor:
    """(B,1,H,W) m -> (B,) the median of each image's valid depth (NaN where it has none): DbPNet's reference."""
    d = depth.float().flatten(1)
    return torch.nanmedian(torch.where(d > 0, d, torch.nan), dim=1).values


def crop_origins(pos: torch.Tensor, size: int, crop: int, gen: torch.Generator, align: int = 32,
                 margin: int | None = None) -> torch.Tensor:
    """(B,) pixel positions of g along one axis of a `size`-pixel axis -> (B,) long origins of `crop`-pixel
    windows (see the section's comment). Draws with `gen` (CPU)."""
    pos = pos.detach().float().cpu()
    if crop >= size:
        return torch.zeros(len(pos), dtype=torch.long)
    margin = crop // 4 if margin is None else margin
    top = size - crop
    cands = torch.arange(0, top + 1, max(1, align))
    if cands[-1] != top:
        cands = torch.cat([cands, torch.tensor([top])])
    lo, hi = (pos - (crop - 1 - margin)).view(-1, 1), (pos - margin).view(-1, 1)
    c = cands.view(1, -1).float()
    miss = (lo - c).clamp(min=0) + (c - hi).clamp(min=0)  # how far each origin leaves g inside the margin
    ok = miss <= miss.min(dim=1, keepdim=True).values + 1e-6  # the allowed ones, else the least short
    pick = torch.multinomial(ok.float(), 1, generator=gen)[:, 0]
    return cands[pick]


def crop_batch(batch: dict, crop_px: int, gen: torch.Generator, align: int = 32, margin: int | None = None) -> dict:
    """A batch of whole frames (rgb (B,3,H,W), depth (B,1,H,W), g normalised) -> the same batch cropped to
    min(crop_px, H) x min(crop_px, W) around each g, g in crop coordinates and `ref` (B,) the whole frames'
    depth reference and `origin` (B, 2) the crops' (x0, y0). Other keys are kept. Runs on the batch's device."""
    rgb, depth, g = batch["rgb"], batch["depth"], batch["g"]
    b, _, h, w = rgb.shape
    ch, cw = min(crop_px, h), min(crop_px, w)
    u = (g[:, 0].float() + 1) * w / 2 - 0.5
    v = (g[:, 1].float() + 1) * h / 2 - 0.5
    x0 = crop_origins(u.round(), w, cw, gen, align, margin)
    y0 = crop_origins(v.round(), h, ch, gen, align, margin)
    out = dict(batch)
    out["rgb"] = torch.stack([rgb[i, :, y:y + ch, x:x + cw] for i, (x, y) in enumerate(zip(x0.tolist(), y0.tolist()))])
    out["depth"] = torch.stack([depth[i, :, y:y + ch, x:x + cw] for i, (x, y) in enumerate(zip(x0.tolist(), y0.tolist()))])
    gx = 2 * (u - x0.to(u.device) + 0.5) / cw - 1
    gy = 2 * (v - y0.to(v.device) + 0.5) / ch - 1
    out["g"] = torch.stack([gx, gy], 1).to(g.dtype)
    out["ref"] = valid_median(depth)
    out["origin"] = torch.stack([x0, y0], 1).to(rgb.device)  # native (x0, y0): where the crop's geometry maps start
    return out


def focal_px(records: list[dict], size: tuple[int, int]) -> float:
    """The cameras' focal length fx in pixels at the training `size` (h, w): the records' fx scaled by the
    resize. A prior assumes one camera: records whose fx per image width differs by over 2 % are refused."""
    if not records:
        raise DataError("no records to read the camera's focal length from")
    per_width = [float(r["intrinsics"]["fx"]) / float(r["width"]) for r in records]
    lo, hi = min(per_width), max(per_width)
    if hi > lo * 1.02:
        raise DataError(f"the stores' cameras differ (fx / width from {lo:.4f} to {hi:.4f}): training.prior "
                        "assumes one camera; train one camera's stores at a time")
    return per_width[0] * size[1]
