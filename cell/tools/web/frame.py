"""The page's picture: the newest record's frame (colour and colourised depth side by side) with the bins and
the last pokes drawn in by `cell camera view`'s renderer (cell/bringup/camera_view.py), as PNG bytes. Rendered once per
record, whichever page asks first."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cell.bringup.camera_view import POKE, PokeMark, auto_scale, colour_depth, render_view
from drivers.base import Frame, Intrinsics
from store import StoreReader, read_frame

NEWEST_RING = (255, 255, 255)  # the latest poke's mark gets a white ring


def _frame_of(row: dict[str, Any], arrays: dict[str, np.ndarray]) -> Frame:
    return Frame(rgb=arrays["rgb"], depth=arrays["depth"], intrinsics=Intrinsics.from_dict(row["intrinsics"]),
                 serial="store", timestamp=float(row["time"]), frame_number=int(row["id"]))


def _plain(frame: Frame, marks: list[PokeMark]) -> np.ndarray:
    """Without a config (no bin geometry to draw): the two panels and the poke marks only."""
    s = auto_scale(frame.rgb.shape[1])
    h, w = frame.depth.shape
    panels = []
    for img in (frame.rgb, colour_depth(frame.depth)):
        big = np.ascontiguousarray(cv2.resize(img, (w * s, h * s), interpolation=cv2.INTER_NEAREST))
        for p in marks:
            c = (int((p.u * w / p.width + 0.5) * s), int((p.v * h / p.height + 0.5) * s))
            cv2.circle(big, c, int(1.5 * s) + 1, (0, 0, 0), -1)
            cv2.circle(big, c, int(1.5 * s), POKE[int(bool(p.y))], -1)
        panels.append(big)
    return np.hstack(panels)


def _ring_newest(img: np.ndarray, mark: PokeMark, frame: Frame) -> None:
    h, w = frame.depth.shape
    s = img.shape[0] // h
    for panel in range(img.shape[1] // (w * s)):
        c = (int((mark.u * w / mark.width + 0.5) * s) + panel * w * s, int((mark.v * h / mark.height + 0.5) * s))
        cv2.circle(img, c, int(3.5 * s), NEWEST_RING, max(1, s // 2), cv2.LINE_AA)


def render_png(root: Path, frame_id: int, pokes: list[dict[str, Any]], cfg=None) -> bytes | None:
    """PNG of record `frame_id`'s frame with `pokes` (the snapshot's rows, newest first) marked by outcome; None
    when the record or its frame cannot be read."""
    with StoreReader.open(root) as store:
        rows = store.rows(["id", "time", "intrinsics", "frame_file"], after_id=int(frame_id) - 1, max_id=int(frame_id))
    if not rows:
        return None
    row = rows[0]
    try:
        arrays = read_frame(root, row["frame_file"], keys=["rgb", "depth"])
    except (OSError, ValueError, KeyError):
        return None
    frame = _frame_of(row, arrays)
    marks = [PokeMark(float(p["g"][0]), float(p["g"][1]), int(p["y"]), int(p["size"][0]), int(p["size"][1]))
             for p in pokes if p.get("g")]
    img = render_view(frame, cfg, marks[::-1], legend=False) if cfg is not None else _plain(frame, marks[::-1])
    if marks:
        _ring_newest(img, marks[0], frame)
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return png.tobytes() if ok else None


class FrameCache:
    """The newest rendered frame, by record id: many pages, one rendering."""

    def __init__(self, root: Path, cfg=None):
        self.root, self.cfg = Path(root), cfg
        self._lock = threading.Lock()
        self._key: tuple | None = None
        self._png: bytes | None = None

    def get(self, frame_id: int, pokes: list[dict[str, Any]]) -> bytes | None:
        key = (int(frame_id), tuple(p["id"] for p in pokes))
        with self._lock:
            if key != self._key:
                self._png, self._key = render_png(self.root, frame_id, pokes, self.cfg), key
            return self._png
