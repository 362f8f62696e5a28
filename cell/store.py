"""The crash-safe dataset store: SQLite (WAL) metadata plus one atomically written frame file per attempt.

The format and the argument for why a kill -9 at any instant leaves every record complete or absent are
in docs/store.md. In short: frame file first (temp name, fsync, rename, fsync dir), then the row in one
committed transaction; a record exists exactly when its row does, and orphan files are swept on open.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import queue
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

FORMAT_VERSION = 1
DB_NAME = "store.sqlite"
FRAMES = "frames"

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


class StoreError(RuntimeError):
    """A store that cannot be opened or is damaged; the message names the directory or record."""


def split_for_episode(episode: int) -> str:
    """Whole episodes, one in ten to test, stable as the store grows."""
    return "test" if episode % 10 == 9 else "train"


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if hasattr(value, "to_dict"):
        return value.to_dict()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass
class Record:
    """One attempt as read back: the row's fields plus lazy access to its images."""

    root: Path
    row: dict[str, Any]

    def __getattr__(self, name: str) -> Any:
        try:
            return self.row[name]
        except KeyError:
            raise AttributeError(name) from None

    @property
    def g(self) -> tuple[float, float]:
        return (self.row["g_u"], self.row["g_v"])

    def arrays(self) -> dict[str, np.ndarray]:
        """rgb, depth and, for sim stores, gt_depth and gt_seg."""
        with np.load(self.root / self.row["frame_file"]) as npz:
            return {k: npz[k] for k in npz.files}


class Store:
    """Append-only writer and reader of one cell's store directory. One thread at a time may use it
    (the daemon hands it from thread to thread, never shares it at once)."""

    def __init__(self, root: Path, conn: sqlite3.Connection, cell_id: str | None, writable: bool):
        self.root, self._conn, self.cell_id, self.writable = root, conn, cell_id, writable
        self.lock = threading.RLock()

    @property
    def _db(self):
        return _Locked(self._conn, self.lock)

    # ------------------------------------------------------------------------------------ opening
    @classmethod
    def open(cls, root: str | Path, cell_id: str | None = None, *, readonly: bool = False) -> "Store":
        root = Path(root)
        db_path = root / DB_NAME
        if readonly:
            if not db_path.is_file():
                raise StoreError(f"{root}: not a dataset store (no {DB_NAME})")
            conn = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=30, check_same_thread=False)
        else:
            (root / FRAMES).mkdir(parents=True, exist_ok=True)
            conn = sqlite3.connect(db_path, timeout=30, isolation_level=None, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        store = cls(root, conn, cell_id, not readonly)
        try:
            if not readonly:
                conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA synchronous=FULL")
            store._init_schema(readonly)
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise StoreError(f"{db_path}: damaged or not a store database ({exc})") from None
        if not readonly:
            store.sweep_orphans()
        return store

    def _init_schema(self, readonly: bool) -> None:
        if not readonly:
            cols = ", ".join(f"{k} {t}" for k, t in COLUMNS.items())
            self._db.execute(f"CREATE TABLE IF NOT EXISTS records (id INTEGER PRIMARY KEY AUTOINCREMENT, {cols})")
            self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            self._db.execute("CREATE INDEX IF NOT EXISTS records_split ON records(split)")
            self._db.execute("INSERT OR IGNORE INTO meta VALUES ('format_version', ?)", (str(FORMAT_VERSION),))
            self._db.execute("INSERT OR IGNORE INTO meta VALUES ('created', ?)", (str(time.time()),))
        version = self.meta("format_version")
        if version is None:
            raise StoreError(f"{self.root}: not a dataset store (no format version)")
        if int(version) != FORMAT_VERSION:
            raise StoreError(f"{self.root}: store format {version}, this software reads {FORMAT_VERSION}")

    def close(self) -> None:
        with self.lock:
            self._conn.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --------------------------------------------------------------------------------------- meta
    def meta(self, key: str, default: str | None = None) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return row[0] if row else default

    def set_meta(self, key: str, value: Any) -> None:
        self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(_jsonable(value))))

    def get_meta_json(self, key: str, default: Any = None) -> Any:
        raw = self.meta(key)
        return default if raw is None else json.loads(raw)

    # -------------------------------------------------------------------------------------- write
    def append(self, meta: dict[str, Any], rgb: np.ndarray, depth: np.ndarray,
               gt_depth: np.ndarray | None = None, gt_seg: np.ndarray | None = None) -> str:
        """Store one attempt; returns its uid. When this returns, the record is durable."""
        if not self.writable:
            raise StoreError(f"{self.root}: opened read-only")
        missing = [k for k in REQUIRED_META if k not in meta]
        unknown = set(meta) - set(COLUMNS)
        if missing or unknown:
            raise StoreError(f"record meta: missing {missing}, unknown {sorted(unknown)}")
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or depth.shape != rgb.shape[:2]:
            raise StoreError(f"record images: rgb {rgb.shape} {rgb.dtype}, depth {depth.shape}")
        uid = meta.get("uid") or uuid.uuid4().hex
        episode = int(meta["episode"])
        rel = Path(FRAMES) / f"{episode:05d}" / f"{uid}.npz"
        sha = self._write_frame(rel, rgb=rgb, depth=depth.astype(np.float32, copy=False),
                                gt_depth=gt_depth, gt_seg=gt_seg)
        row = {k: _jsonable(v) for k, v in meta.items()}
        row.update(uid=uid, time=row.get("time", time.time()), cell_id=row.get("cell_id", self.cell_id),
                   split=split_for_episode(episode), height=depth.shape[0], width=depth.shape[1],
                   frame_file=str(rel), frame_sha256=sha, y=int(row["y"]))
        if row["cell_id"] is None:
            raise StoreError("record meta: no cell_id (pass cell_id to Store.open or in meta)")
        for k in JSON_COLUMNS & set(row):
            row[k] = json.dumps(row[k])
        names = list(row)
        with self.lock:
            self._conn.execute(f"INSERT INTO records ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})",
                         [row[n] for n in names])
        return uid

    def _write_frame(self, rel: Path, **arrays: np.ndarray | None) -> str:
        buf = io.BytesIO()
        np.savez(buf, **{k: v for k, v in arrays.items() if v is not None})
        data = buf.getvalue()
        final = self.root / rel
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(final.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        _fsync_dir(final.parent)
        return hashlib.sha256(data).hexdigest()

    def sweep_orphans(self) -> int:
        """Delete frame files that no committed row names (left by a kill between file and row)."""
        known = {r[0] for r in self._db.execute("SELECT frame_file FROM records")}
        removed = 0
        for path in (self.root / FRAMES).rglob("*"):
            if path.is_file() and (path.suffix == ".tmp" or str(path.relative_to(self.root)) not in known):
                path.unlink()
                removed += 1
        return removed

    # --------------------------------------------------------------------------------------- read
    def __len__(self) -> int:
        return self._db.execute("SELECT COUNT(*) FROM records").fetchone()[0]

    def records(self, split: str | None = None, after_id: int = 0) -> Iterator[Record]:
        sql, args = "SELECT * FROM records WHERE id > ?", [after_id]
        if split is not None:
            sql += " AND split = ?"
            args.append(split)
        with self.lock:
            rows = self._conn.execute(sql + " ORDER BY id", args).fetchall()
        for row in rows:
            d = dict(row)
            for k in JSON_COLUMNS:
                if d.get(k) is not None:
                    d[k] = json.loads(d[k])
            yield Record(self.root, d)

    def last_id(self) -> int:
        return self._db.execute("SELECT COALESCE(MAX(id), 0) FROM records").fetchone()[0]

    def info(self) -> dict[str, Any]:
        q = self._db.execute
        by_split = {s: {"records": n, "successes": int(k or 0)} for s, n, k in
                    q("SELECT split, COUNT(*), SUM(y) FROM records GROUP BY split")}
        total, successes = q("SELECT COUNT(*), COALESCE(SUM(y), 0) FROM records").fetchone()
        episodes = [r[0] for r in q("SELECT DISTINCT episode FROM records ORDER BY episode")]
        reasons = dict(q("SELECT reason, COUNT(*) FROM records GROUP BY reason").fetchall())
        return {"path": str(self.root), "records": total, "successes": successes,
                "success_rate": successes / total if total else 0.0, "splits": by_split,
                "episodes": len(episodes), "episode_ids": episodes, "stop_reasons": reasons,
                "cells": [r[0] for r in q("SELECT DISTINCT cell_id FROM records")]}

    def verify(self) -> list[str]:
        """Problems found (empty when every record is complete): integrity, files, hashes."""
        problems = []
        check = self._db.execute("PRAGMA integrity_check").fetchone()[0]
        if check != "ok":
            problems.append(f"database: {check}")
        for rec in self.records():
            path = self.root / rec.frame_file
            try:
                digest = hashlib.sha256(path.read_bytes()).hexdigest()
            except FileNotFoundError:
                problems.append(f"record {rec.id} ({rec.uid}): frame file {rec.frame_file} is missing")
                continue
            if digest != rec.frame_sha256:
                problems.append(f"record {rec.id} ({rec.uid}): frame file {rec.frame_file} does not match its hash")
        return problems


class _Locked:
    """The connection, with every execute under the store's lock (the daemon writes on one thread while
    the control thread reads counts)."""

    def __init__(self, conn: sqlite3.Connection, lock: threading.RLock):
        self._conn, self._lock = conn, lock

    def execute(self, *args):
        with self._lock:
            return _Rows(self._conn.execute(*args).fetchall())


class _Rows(list):
    def fetchone(self):
        return self[0] if self else None

    def fetchall(self):
        return list(self)


class AsyncWriter:
    """Appends records on a background thread so the pick loop never waits on fsync.

    A submitted record becomes durable a few milliseconds later; a kill in between leaves it absent, never
    partial (the store's own guarantee). `flush()` waits for everything submitted; an error on the writer
    thread is raised by the next `submit` or `flush`, so a failing disk stops the cell instead of dropping
    records silently.
    """

    def __init__(self, store: Store, max_pending: int = 64):
        self.store = store
        self._q: queue.Queue = queue.Queue(maxsize=max_pending)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="store-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    self.store.append(*item[0], **item[1])
            except BaseException as exc:  # kept for the loop's thread to raise
                self._error = exc
            finally:
                self._q.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            raise StoreError(f"writing to {self.store.root} failed: {self._error}") from self._error

    def submit(self, meta: dict[str, Any], rgb: np.ndarray, depth: np.ndarray,
               gt_depth: np.ndarray | None = None, gt_seg: np.ndarray | None = None) -> str:
        self._raise()
        meta = dict(meta, uid=meta.get("uid") or uuid.uuid4().hex)
        self._q.put(((meta, rgb, depth), {"gt_depth": gt_depth, "gt_seg": gt_seg}))
        return meta["uid"]

    @property
    def pending(self) -> int:
        return self._q.unfinished_tasks

    def flush(self) -> None:
        self._q.join()
        self._raise()

    def close(self) -> None:
        self.flush()
        self._q.put(None)
        self._thread.join(timeout=10)
