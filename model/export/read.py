"""Reading an export back as a store is read: rows in store-id order with the store's columns, and frames.

`ExportReader` answers the part of `store.StoreReader` that training, evaluation and replay use (`rows`
with its filters, `last_id`, `__len__`), so `model.data` reads a LeRobot or plain-Parquet export as it reads
a store. A row's `frame_file` is a locator, `FILE#ROW` (the data file and the row in it), that `read_frame`
resolves; it reads the row group holding that row once and keeps the last two (frames are read in order).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model.export.features import DEPTH, RGB, ExportError, decode_image, store_row
from model.export.write import EXPORT_META, PLAIN_TABLE

LOCATOR = "#"


def export_format(root: str | Path) -> str | None:
    """"lerobot" or "parquet" for a directory an export wrote, else None."""
    meta = Path(root) / EXPORT_META
    if not meta.is_file():
        return None
    try:
        return json.loads(meta.read_text()).get("format")
    except (OSError, ValueError):
        return None


def is_frame_locator(frame_file: str) -> bool:
    return LOCATOR in str(frame_file)


class ExportReader:
    """Read access to one export directory (see the module doc)."""

    writable = False

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.format = export_format(self.root)
        if self.format is None:
            raise ExportError(f"{self.root}: not an export (no {EXPORT_META})")
        files = sorted(self.root.glob("data/chunk-*/file-*.parquet")) if self.format == "lerobot" else [self.root / PLAIN_TABLE]
        self.files = [p.relative_to(self.root).as_posix() for p in files if p.is_file()]
        if not self.files:
            raise ExportError(f"{self.root}: an export without its data files")
        self._rows: list[dict] | None = None

    @classmethod
    def open(cls, root: str | Path) -> ExportReader:
        return cls(root)

    def close(self) -> None:
        self._rows = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _all_rows(self) -> list[dict]:
        if self._rows is None:
            import pyarrow.parquet as pq

            rows = []
            for rel in self.files:
                pf = pq.ParquetFile(self.root / rel)
                names = [n for n in pf.schema_arrow.names if n not in (RGB, DEPTH, "rgb_file", "depth_file")]
                for k, values in enumerate(pf.read(columns=names).to_pylist()):
                    row = store_row(values)
                    row["frame_file"], row["frame_sha256"] = f"{rel}{LOCATOR}{k}", None
                    rows.append(row)
            self._rows = sorted(rows, key=lambda r: r["id"])
        return self._rows

    def __len__(self) -> int:
        return len(self._all_rows())

    def last_id(self) -> int:
        rows = self._all_rows()
        return rows[-1]["id"] if rows else 0

    def rows(self, columns: Sequence[str] | None = None, *, split: str | None = None, after_id: int = 0,
             max_id: int | None = None, labelled: bool = False, exclude_reasons: Sequence[str] = (),
             limit: int | None = None) -> list[dict[str, Any]]:
        """As `StoreReader.rows`."""
        out = []
        for r in self._all_rows():
            if r["id"] <= after_id or (max_id is not None and r["id"] > max_id) or (split is not None and r["split"] != split):
                continue
            if (labelled and (r["z_cam"] is None or r["g_u"] is None)) or r["reason"] in exclude_reasons:
                continue
            out.append({k: r[k] for k in columns} if columns else dict(r))
            if limit is not None and len(out) >= limit:
                break
        return out


@functools.lru_cache(maxsize=2)
def _row_group(path: str, mtime: float, group: int, columns: tuple[str, ...]):
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).read_row_group(group, columns=list(columns)).to_pylist()


@functools.lru_cache(maxsize=64)
def _group_starts(path: str, mtime: float) -> list[int]:
    import pyarrow.parquet as pq

    md = pq.ParquetFile(path).metadata
    starts, n = [], 0
    for i in range(md.num_row_groups):
        starts.append(n)
        n += md.row_group(i).num_rows
    return [*starts, n]


def read_frame(root: str | Path, locator: str) -> dict[str, np.ndarray]:
    """rgb (H x W x 3 uint8) and depth (H x W float32 m, NaN = hole) of the row `locator` names."""
    rel, _, k = str(locator).rpartition(LOCATOR)
    path = Path(root) / rel
    try:
        key, k = str(path), int(k)
        mtime = path.stat().st_mtime
        starts = _group_starts(key, mtime)
        group = int(np.searchsorted(starts, k, side="right")) - 1
        if not 0 <= k < starts[-1]:
            raise ExportError(f"{locator}: no such row")
        plain = rel.endswith(PLAIN_TABLE)
        row = _row_group(key, mtime, group, ("rgb_file", "depth_file") if plain else (RGB, DEPTH))[k - starts[group]]
    except (OSError, ValueError) as exc:
        raise ExportError(f"{root}: cannot read frame {locator} ({exc})") from None
    if plain:
        with np.load(Path(root) / row["depth_file"]) as npz:
            depth = npz["depth"]
        return {"rgb": decode_image((Path(root) / row["rgb_file"]).read_bytes()), "depth": depth}
    return {"rgb": decode_image(row[RGB]["bytes"]), "depth": decode_image(row[DEPTH]["bytes"]).astype(np.float32, copy=False)}
