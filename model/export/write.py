"""Writing an export of a store: LeRobot's dataset layout, or plain Parquet with PNG / NPZ files beside it.

Both stream: store rows are read a page at a time, images one record at a time, and Parquet rows leave
memory in row groups of about GROUP_BYTES (`pyarrow.parquet.ParquetWriter`), so memory does not grow with
the store. Both are atomic: everything is written into `.OUT.partial` beside OUT and renamed into place
when complete, so OUT is either the whole export or untouched (a killed export leaves only the partial
folder, which the next export of the same OUT removes: it is marked as ours).

LeRobot layout (v3.0, as lerobot 0.6.2 writes it, src/lerobot/datasets/utils.py and dataset_metadata.py):
    data/chunk-CCC/file-FFF.parquet              frames (one per poke), images embedded, files of ~100 MB
    meta/info.json, meta/stats.json              features and counts; per-feature statistics
    meta/tasks.parquet                           the one task (index: task, column: task_index)
    meta/episodes/chunk-000/file-000.parquet     one row per episode (a bin fill): where its frames are
    README.md                                    the dataset card
Episodes are the store's (`episode`), in the store's order; an episode is never split across data files.

Plain layout:
    pokes.parquet                                one row per poke: the record's columns, the image paths
    frames/EEEEE/UID.png, frames/EEEEE/UID.depth.npz   RGB; depth (`depth`, float32 metres, NaN = hole)
    export.json, README.md
"""

from __future__ import annotations

import os
import shutil
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from model.export.card import card_text
from model.export.features import (
    DEPTH,
    FPS,
    LEROBOT_CODEBASE_VERSION,
    RGB,
    STORE_ID,
    TASK,
    ExportError,
    arrow_schema,
    frame_features,
    png_bytes,
    record_features,
    record_values,
    tiff_bytes,
)
from model.export.stats import RunningStats
from store import StoreError, StoreReader, atomic_write_json, fsync_dir, read_frame

FORMATS = ("lerobot", "parquet")
PAGE = 256  # store rows read at a time
GROUP_BYTES = 32 << 20  # a Parquet row group holds about this much
FILE_MB = 100  # LeRobot's DEFAULT_DATA_FILE_SIZE_IN_MB: a new data file starts at an episode past it
CHUNK_FILES = 1000  # LeRobot's DEFAULT_CHUNK_SIZE: files per chunk directory
PARTIAL_MARK = ".export-partial"
EXPORT_META = "export.json"
PLAIN_TABLE = "pokes.parquet"
OWN_NAMES = {"data", "meta", "frames", "README.md", EXPORT_META, PLAIN_TABLE}  # what an export folder holds


def partial_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.partial"


def _rows(store: StoreReader):
    after = 0
    while rows := store.rows(after_id=after, limit=PAGE):
        yield from rows
        after = rows[-1]["id"]


def _first_shape(store: StoreReader) -> tuple[int, int, int | None]:
    """(height, width, joints) of the store's records; one export holds one camera and one robot."""
    sizes, joints, after = set(), None, 0
    while rows := store.rows(("id", "height", "width", "q"), after_id=after, limit=PAGE * 16):
        sizes |= {(r["height"], r["width"]) for r in rows}
        joints = joints or next((len(r["q"]) for r in rows if r["q"] is not None), None)
        after = rows[-1]["id"]
    if not sizes:
        raise ExportError(f"{store.root}: the store holds no records")
    if len(sizes) > 1:
        raise ExportError(f"{store.root}: records of {len(sizes)} image sizes "
                          f"({', '.join(f'{w}x{h}' for h, w in sorted(sizes))}): an export holds one camera's")
    (h, w), = sizes
    return h, w, joints


class _Table:
    """A Parquet file written in row groups of about GROUP_BYTES."""

    def __init__(self, path: Path, schema):
        import pyarrow as pa
        import pyarrow.parquet as pq

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.schema = path, schema
        # No dictionary for the images: no two are alike, and looking for repeats costs time.
        plain = [f.name for f in schema if not pa.types.is_struct(f.type)]
        self.writer = pq.ParquetWriter(path, schema, compression="snappy", use_dictionary=plain)
        self.rows: list[dict] = []
        self.nbytes = 0

    def add(self, row: dict, nbytes: int = 0) -> None:
        self.rows.append(row)
        self.nbytes += nbytes + 512
        if self.nbytes >= GROUP_BYTES:
            self.flush()

    def flush(self) -> None:
        import pyarrow as pa

        if self.rows:
            self.writer.write_table(pa.Table.from_pylist(self.rows, schema=self.schema))
            self.rows, self.nbytes = [], 0

    def close(self) -> None:
        self.flush()
        self.writer.close()


class LeRobotWriter:
    def __init__(self, root: Path, height: int, width: int, joints: int | None):
        self.root, self.features = root, frame_features(height, width, joints)
        self.schema = arrow_schema(self.features)
        self.stats = {k: RunningStats() for k, f in self.features.items() if f["dtype"] not in ("string",)}
        self.episodes: list[dict] = []
        self.table: _Table | None = None
        self.chunk = self.file = self.frames = 0
        self.episode_key = None

    def _data_path(self) -> Path:
        return self.root / f"data/chunk-{self.chunk:03d}/file-{self.file:03d}.parquet"

    def _start_episode(self, store_episode: int, split: str) -> None:
        if self.table is not None and self.table.path.stat().st_size + self.table.nbytes >= FILE_MB << 20:
            self.table.close()
            self.table = None
            self.file += 1
            if self.file == CHUNK_FILES:
                self.chunk, self.file = self.chunk + 1, 0
        if self.table is None:
            self.table = _Table(self._data_path(), self.schema)
        self.episodes.append({"episode_index": len(self.episodes), "tasks": [TASK], "length": 0,
                              "data/chunk_index": self.chunk, "data/file_index": self.file,
                              "dataset_from_index": self.frames, "dataset_to_index": self.frames,
                              "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                              "episode": store_episode, "split": split})

    def add(self, row: dict, rgb: np.ndarray, depth: np.ndarray) -> None:
        if self.episode_key != row["episode"]:
            self._start_episode(row["episode"], row["split"])
            self.episode_key = row["episode"]
        ep = self.episodes[-1]
        values = record_values(row, self.features)
        values.update({RGB: {"bytes": png_bytes(rgb), "path": None}, DEPTH: {"bytes": tiff_bytes(depth), "path": None},
                       "timestamp": ep["length"] / FPS, "frame_index": ep["length"], "episode_index": ep["episode_index"],
                       "index": self.frames, "task_index": 0})
        self.table.add(values, len(values[RGB]["bytes"]) + len(values[DEPTH]["bytes"]))
        for k, acc in self.stats.items():
            if k == RGB:
                acc.add_rgb(rgb)
            elif k == DEPTH:
                acc.add_depth(depth)
            elif values.get(k) is not None:
                acc.add(values[k])
        ep["length"] += 1
        ep["dataset_to_index"] += 1
        self.frames += 1

    def finish(self, source: dict) -> dict:
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.table.close()
        meta = self.root / "meta"
        (meta / "episodes/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), meta / "episodes/chunk-000/file-000.parquet")
        pd.DataFrame({"task_index": [0]}, index=pd.Index([TASK], name="task")).to_parquet(meta / "tasks.parquet")
        stats = {}
        for k, acc in self.stats.items():
            acc.reduce()
            if acc.n is not None and np.max(acc.n) > 0:
                image = self.features[k]["dtype"] == "image"
                stats[k] = acc.to_dict(scale=255.0 if k == RGB else 1.0, image=image)
        atomic_write_json(meta / "stats.json", stats)
        info = {"codebase_version": LEROBOT_CODEBASE_VERSION, "robot_type": source.get("robot_type"),
                "total_episodes": len(self.episodes), "total_frames": self.frames, "total_tasks": 1,
                "chunks_size": CHUNK_FILES, "data_files_size_in_mb": FILE_MB, "video_files_size_in_mb": 200, "fps": FPS,
                "splits": {"train": f"0:{len(self.episodes)}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
                "features": self.features}
        atomic_write_json(meta / "info.json", info)
        return info


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """What `np.savez_compressed` writes (np.load reads it), at zlib level 1: its default level 6 took several
    times as long for next to no saving (docs/measurements.md)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for name, a in arrays.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)


class PlainWriter:
    def __init__(self, root: Path, height: int, width: int, joints: int | None):
        import pyarrow as pa

        self.root = root
        self.features = record_features(joints)
        schema = arrow_schema(self.features)
        self.table = _Table(root / PLAIN_TABLE, schema.append(pa.field("rgb_file", pa.string()))
                            .append(pa.field("depth_file", pa.string())).with_metadata(schema.metadata))
        self.frames, self.episodes = 0, set()

    def add(self, row: dict, rgb: np.ndarray, depth: np.ndarray) -> None:
        stem = f"frames/{int(row['episode']):05d}/{row['uid']}"
        (self.root / stem).parent.mkdir(parents=True, exist_ok=True)
        (self.root / f"{stem}.png").write_bytes(png_bytes(rgb))
        write_npz(self.root / f"{stem}.depth.npz", depth=depth.astype(np.float32, copy=False))
        self.table.add({**record_values(row, self.features), "rgb_file": f"{stem}.png", "depth_file": f"{stem}.depth.npz"})
        self.frames += 1
        self.episodes.add(row["episode"])

    def finish(self, source: dict) -> dict:
        self.table.close()
        info = {"format": "dbp-parquet", "total_frames": self.frames, "total_episodes": len(self.episodes),
                "features": self.features}
        return info


def export(source: str | Path, out: str | Path, fmt: str = "lerobot",
           progress: Callable[[int], None] | None = None) -> dict:
    """Export the store at `source` into `out` (absent, or empty: the caller decides whether it may be
    replaced) in `fmt`; returns {"frames", "episodes", "bytes", "seconds"}. `progress(n)` after each poke.
    ExportError (or StoreError) naming the problem; `out` is untouched then."""
    if fmt not in FORMATS:
        raise ExportError(f"format {fmt!r}: must be one of {', '.join(FORMATS)}")
    source, out = Path(source), Path(out)
    t0 = time.monotonic()
    foreign = sorted(p.name for p in out.iterdir() if p.name not in OWN_NAMES) if out.is_dir() else []
    if foreign:  # a re-export replaces the folder whole: never what someone put beside the data
        raise ExportError(f"{out} holds files no export wrote ({', '.join(foreign[:5])}): move them away first")
    tmp = partial_dir(out)
    if tmp.exists():
        if not (tmp / PARTIAL_MARK).is_file():
            raise ExportError(f"{tmp} exists and is not a partial export: move it away")
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    (tmp / PARTIAL_MARK).write_text("an export in progress; removed when it completes or by the next export\n")
    try:
        with StoreReader.open(source) as store:
            h, w, joints = _first_shape(store)
            writer = (LeRobotWriter if fmt == "lerobot" else PlainWriter)(tmp, h, w, joints)
            for row in _rows(store):
                try:
                    arrays = read_frame(source, row["frame_file"], row["frame_sha256"], keys=("rgb", "depth"))
                except (OSError, ValueError, KeyError, StoreError) as exc:
                    raise ExportError(f"record {row['uid']} of {source}: {exc}") from None
                writer.add(row, arrays["rgb"], arrays["depth"])
                if progress:
                    progress(1)
            source_info = {"path": str(source.resolve()), "records": writer.frames,
                           "cells": store.info()["cells"], "robot_type": None}
        info = writer.finish(source_info)
        atomic_write_json(tmp / EXPORT_META, {"format": fmt, "source": source_info, "exported": time.time(),
                                              "store_ids": STORE_ID})
        (tmp / "README.md").write_text(card_text(fmt, info, source_info))
        (tmp / PARTIAL_MARK).unlink()
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    nbytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"frames": info["total_frames"], "episodes": info["total_episodes"], "bytes": nbytes,
            "seconds": time.monotonic() - t0}


def _swap_into_place(tmp: Path, out: Path) -> None:
    """`tmp` becomes `out`: over an empty `out` in one rename; over an earlier export of ours (the caller
    checked) by setting the old one aside first and deleting it once the new one is in place."""
    old = None
    if out.exists() and any(out.iterdir()):
        old = out.parent / f".{out.name}.old"
        shutil.rmtree(old, ignore_errors=True)
        os.rename(out, old)
    os.replace(tmp, out)
    fsync_dir(out.parent)
    if old is not None:
        shutil.rmtree(old)
