"""The record: one poke (attempt) as the cell collects it, and the `records` table it is stored in.

This file and docs/store.md are the whole definition of the dataset format: to change the record, change
`Poke` and `COLUMNS` here (the conversions between them follow `Poke`'s fields), and the table in docs/store.md.

The paper's tuple is `(I, D, g, y, z)`: `Poke.rgb` is I, `Poke.depth` is D, `g` the contact pixel, `y` the
outcome and `z` the tooltip height at contact (`z_cam`, the same point's depth along the camera's optical
axis, is the training target). The rest says where, when and how the attempt happened.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, TypedDict

import numpy as np

from store.splits import split_for_episode

FORMAT_VERSION = 1

COLUMNS: dict[str, str] = {  # name -> SQL type; JSON columns are marked in JSON_COLUMNS
    "uid": "TEXT NOT NULL UNIQUE", "time": "REAL NOT NULL", "cell_id": "TEXT NOT NULL",
    "episode": "INTEGER NOT NULL", "bin": "TEXT NOT NULL", "split": "TEXT NOT NULL",
    "width": "INTEGER NOT NULL", "height": "INTEGER NOT NULL", "intrinsics": "TEXT NOT NULL",
    "T_base_cam": "TEXT NOT NULL", "cmd_u": "REAL", "cmd_v": "REAL", "g_u": "REAL", "g_v": "REAL",
    "y": "INTEGER NOT NULL", "z": "REAL", "z_cam": "REAL", "contact": "TEXT", "q": "TEXT",
    "force": "REAL", "vacuum": "REAL", "reason": "TEXT NOT NULL", "frame_file": "TEXT NOT NULL",
    "frame_sha256": "TEXT NOT NULL", "gt_z_cam": "REAL", "extra": "TEXT",
}
JSON_COLUMNS = {"intrinsics", "T_base_cam", "contact", "q", "extra"}
REQUIRED_META = ("episode", "bin", "intrinsics", "T_base_cam", "y", "reason")
# Filled in by the store when a record is written, never by its collector.
STORE_COLUMNS = ("split", "width", "height", "frame_file", "frame_sha256")


class PokeExtra(TypedDict, total=False):
    """The keys of `Poke.extra` that the cell's loop writes and its readers (the status page, the closed-loop
    bench) rely on. Collectors add keys of their own beside them (frame_number, policy, replayed_uid, ...)."""

    approach: dict[str, Any] | None  # the approach the descent took (`cell.approach.Approach.record()`), or None
    carried: bool  # an item came out of the pick bin
    dropped: bool  # carried, and its seal was lost before the place bin (it fell between the bins)
    interrupted: str  # the error that stopped the cell after a timed-out descent was labelled
    label_shift: float  # m the label's point lies along the tool's axis from the FK tooltip (cell/labels.py; 0 before)
    frame_reused: int  # pokes the frame served before this one (cell/frame_reuse.py: after misses); 0: captured for it
    attempt_timestamp: float  # the camera's clock when the loop took the frame up for this poke (cell/throughput.py)


@dataclass(kw_only=True)
class Poke:
    """One attempt, complete: what `Store.append` and `AsyncWriter.submit` take. Units are SI, pixels are
    (u, v) = (column, row), frames as in docs/store.md."""

    # The paper's tuple (I, D, g, y, z).
    rgb: np.ndarray  # I: H x W x 3 uint8, captured before the attempt
    depth: np.ndarray  # D: H x W metres aligned to rgb, 0 or NaN = hole
    g: tuple[float, float] | None = None  # the pixel where the tooltip made contact (FK contact projected)
    y: int  # 1 = vacuum seal, 0 = failure
    z: float | None = None  # tooltip height at contact in the base frame (m), from FK of q
    z_cam: float | None = None  # the contact point's depth along the camera's optical axis (m): the target
    # Where and how.
    episode: int  # the stretch between two bin resets, from 0
    bin: str  # the pick bin at the time: "A" or "B"
    intrinsics: dict[str, Any]  # width, height, fx, fy, ppx, ppy, model, coeffs
    T_base_cam: np.ndarray  # 4 x 4
    cmd: tuple[float, float] | None = None  # the commanded grasp pixel
    contact: np.ndarray | None = None  # the labelled point in the base frame (m): the FK tooltip, extra["label_shift"] along the tool
    q: np.ndarray | None = None  # joint angles at contact (rad)
    force: float | None = None  # TCP force magnitude at contact (N)
    vacuum: float | None = None  # vacuum level at contact, 0..1
    reason: str  # why the descent stopped: vacuum_seal, force, travel_limit, timeout
    # Ground truth (sim only).
    gt_z_cam: float | None = None  # the true surface depth at g along the optical axis (m)
    gt_depth: np.ndarray | None = None  # H x W float32 true depth
    gt_seg: np.ndarray | None = None  # H x W int16 item index, -1 for bins and floor, -2 the arm
    extra: dict[str, Any] = field(default_factory=dict)  # anything else (JSON-able); known keys: PokeExtra
    # Identity: the store fills in what is left None.
    time: float = field(default_factory=time.time)  # UNIX time of the attempt (s)
    cell_id: str | None = None
    uid: str | None = None

    @property
    def split(self) -> str:
        return split_for_episode(self.episode)

    def columns(self) -> dict[str, Any]:
        """The record's values by column name, as `Store.append` stores them (all but what the store
        fills in: split, image size, frame file and hash; and uid and cell_id where they are None)."""
        row: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in FRAME_FIELDS or (f.name in IDENTITY_FIELDS and value is None):
                continue
            if f.name in PIXEL_FIELDS:
                row.update(zip(PIXEL_FIELDS[f.name], value if value is not None else (None, None)))
            else:
                row[f.name] = int(value) if f.name == "y" else value
        return row

    @classmethod
    def from_row(cls, row: dict[str, Any], arrays: dict[str, np.ndarray]) -> Poke:
        """A stored record back as a Poke: its row (JSON columns decoded) and its frame file's arrays."""
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name in FRAME_FIELDS:
                kw[f.name] = arrays[f.name] if f.name in ("rgb", "depth") else arrays.get(f.name)
            elif f.name in PIXEL_FIELDS:
                a, b = PIXEL_FIELDS[f.name]
                kw[f.name] = None if row.get(a) is None else (row[a], row[b])
            elif row.get(f.name) is not None:  # a NULL column takes the field's default (extra: {})
                kw[f.name] = _DECODE.get(f.name, _same)(row[f.name])
        return cls(**kw)


# How `Poke`'s fields map to columns: images go to the frame file, pixels to two columns each, the rest to
# the column of their own name (COLUMNS), decoded on reading by `_DECODE`.
FRAME_FIELDS = ("rgb", "depth", "gt_depth", "gt_seg")
PIXEL_FIELDS = {"g": ("g_u", "g_v"), "cmd": ("cmd_u", "cmd_v")}
IDENTITY_FIELDS = ("uid", "cell_id")  # the store fills these in when they are None
_DECODE: dict[str, Callable[[Any], Any]] = {
    "y": int, "episode": int, "T_base_cam": lambda v: np.asarray(v, float).reshape(4, 4),
    "contact": lambda v: np.asarray(v, float), "q": lambda v: np.asarray(v, float),
}


def _same(value: Any) -> Any:
    return value


def jsonable(value: Any) -> Any:
    """numpy arrays and scalars, and objects with `to_dict` (Intrinsics), as plain JSON values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if hasattr(value, "to_dict"):
        return value.to_dict()
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


def encode_row(row: dict[str, Any]) -> dict[str, Any]:
    """A row as SQLite stores it: JSON columns as text."""
    return {k: json.dumps(v) if k in JSON_COLUMNS else v for k, v in row.items()}


def decode_row(row) -> dict[str, Any]:
    """A row as read from SQLite (any mapping), JSON columns decoded."""
    d = dict(row)
    for k in JSON_COLUMNS & set(d):
        if d[k] is not None:
            d[k] = json.loads(d[k])
    return d
