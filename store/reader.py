"""Reading a store: read-only, by anyone (training, evaluation, replay, a fleet), while its daemon writes.

`StoreReader.open(DIR)` opens the database with `mode=ro`, or on a read-only directory or medium (where
SQLite cannot create the WAL index) with `immutable=1`, and refuses a format it does not read. Rows come
back as dicts with their JSON columns decoded (`rows`), or as `Record`s that load their images lazily
(`records`); `read_frame` loads a frame file, checked against its SHA-256 when given one.
"""

from __future__ import annotations

import io
import json
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from store.checkpoint import Checkpoint
from store.errors import FrameMismatch, FrameMissing, StoreError
from store.files import read_regular, sha256_bytes
from store.frame_io import frame_path, open_frame
from store.layout import DB_NAME, FRAME_META, MAX_FRAME_BYTES, frame_files
from store.record import COLUMNS, FORMAT_VERSION, Poke, decode_row
from store.verify import unreferenced_files, verify


def recover_hint(root: Path) -> str:
    return f"; `cell data recover {root}` rebuilds it from the frame files" if frame_files(root) else ""


def check_format(db, root: Path) -> None:
    """StoreError unless the database (a connection, or anything with `execute`) is a store of FORMAT_VERSION."""
    row = db.execute("SELECT value FROM meta WHERE key = 'format_version'").fetchone()
    if row is None:
        raise StoreError(f"{root}: not a dataset store (no format version)")
    if int(row[0]) != FORMAT_VERSION:
        raise StoreError(f"{root}: store format {row[0]}, this software reads {FORMAT_VERSION}")


def connect_readonly(root: str | Path) -> sqlite3.Connection:
    """A read-only connection to a store's database (rows as `sqlite3.Row`); StoreError naming the problem."""
    root = Path(root)
    db_path = root / DB_NAME
    if not db_path.is_file():
        raise StoreError(f"{root}: not a dataset store (no {DB_NAME}){recover_hint(root)}")
    # mode=ro still needs to create the WAL index beside the database; on a read-only directory or
    # medium that fails, and immutable=1 (no locking, no WAL) is the way to read it.
    for uri in (f"file:{db_path}?mode=ro", f"file:{db_path}?immutable=1"):
        conn = sqlite3.connect(uri, uri=True, timeout=30, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        try:
            check_format(conn, root)
            return conn
        except sqlite3.OperationalError as exc:
            conn.close()
            error = exc
            if "unable to open" not in str(exc) and "readonly" not in str(exc):
                break
        except sqlite3.DatabaseError as exc:
            conn.close()
            error = exc
            break
        except StoreError:
            conn.close()
            raise
    raise StoreError(f"{db_path}: damaged or not a store database ({error}){recover_hint(root)}")


def read_frame(root: str | Path, frame_file: str, sha256: str | None = None,
               keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """A frame file's arrays: rgb, depth and, for sim stores, gt_depth and gt_seg (or only `keys`: a
    KeyError names one the file lacks). With `sha256`, the file is checked first: FrameMissing when it is
    not there, FrameMismatch when its content is not the one its row names. Without, a missing or
    unreadable file raises what numpy raises (OSError, ValueError). Either way only a regular file under
    DIR/frames is read, no bigger than a frame can be: FrameMissing names any other."""
    path = frame_path(Path(root), frame_file)
    if path is None:
        raise FrameMissing(f"frame file {str(frame_file)[:200]} is outside the store's frames/ folder (or a symlink out of it): not read")
    try:
        if sha256 is None:  # lazily: only the arrays asked for are read
            with open_frame(path) as f, np.load(f) as npz:
                return _arrays(npz, keys)
        data = read_regular(path, MAX_FRAME_BYTES)
    except OSError as exc:
        if sha256 is None:
            raise
        if isinstance(exc, FileNotFoundError):
            raise FrameMissing(f"frame file {frame_file} is missing") from None
        raise FrameMissing(f"frame file {frame_file} cannot be read ({exc.strerror or exc})") from None
    if sha256_bytes(data) != sha256:
        raise FrameMismatch(f"frame file {frame_file} does not match its hash")
    with np.load(io.BytesIO(data)) as npz:
        return _arrays(npz, keys)


def _arrays(npz, keys: Sequence[str] | None) -> dict[str, np.ndarray]:
    return {k: npz[k] for k in (keys if keys is not None else npz.files) if k != FRAME_META}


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

    def arrays(self, check_hash: bool = False) -> dict[str, np.ndarray]:
        """rgb, depth and, for sim stores, gt_depth and gt_seg (see `read_frame`)."""
        return read_frame(self.root, self.row["frame_file"], self.row["frame_sha256"] if check_hash else None)

    def poke(self, check_hash: bool = False) -> Poke:
        """The whole record, images loaded, as the `Poke` it was written from."""
        return Poke.from_row(self.row, self.arrays(check_hash))


class StoreReader:
    """Read access to one store directory. One thread at a time may use it, or several under `lock`."""

    writable = False

    def __init__(self, root: Path, conn: sqlite3.Connection):
        self.root, self._conn = Path(root), conn
        self.lock = threading.RLock()
        self._checkpoint = Checkpoint(self.root)

    @classmethod
    def open(cls, root: str | Path) -> StoreReader:
        return cls(Path(root), connect_readonly(root))

    @property
    def _db(self) -> _Locked:
        return _Locked(self._conn, self.lock)

    def close(self) -> None:
        with self.lock:
            self._conn.close()
            self._checkpoint.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --------------------------------------------------------------------------------------- meta
    def meta(self, key: str, default: str | None = None) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return row[0] if row else default

    def get_meta_json(self, key: str, default: Any = None) -> Any:
        raw = self.meta(key)
        return default if raw is None else json.loads(raw)

    # -------------------------------------------------------------------------------------- rows
    def __len__(self) -> int:
        return self._db.execute("SELECT COUNT(*) FROM records").fetchone()[0]

    def last_id(self) -> int:
        return self._db.execute("SELECT COALESCE(MAX(id), 0) FROM records").fetchone()[0]

    def ids_given_out(self) -> int:
        """The highest record id ever given out: ids are never reused (AUTOINCREMENT), so a frame carrying
        a lower one and no row is a committed record the database has lost (see `store.frame_io.lost_frames`)."""
        try:
            seq = self._db.execute("SELECT seq FROM sqlite_sequence WHERE name = 'records'").fetchone()
        except sqlite3.OperationalError:  # no AUTOINCREMENT table yet
            seq = None
        return max(self.last_id(), seq[0] if seq else 0)

    def committed(self) -> tuple[set[str], int]:
        """Every record's uid, and the highest id given out (what `store.frame_io.lost_frames` checks)."""
        with self.lock:
            return {r[0] for r in self._db.execute("SELECT uid FROM records")}, self.ids_given_out()

    def rows(self, columns: Sequence[str] | None = None, *, split: str | None = None, after_id: int = 0,
             max_id: int | None = None, labelled: bool = False, exclude_reasons: Sequence[str] = (),
             limit: int | None = None) -> list[dict[str, Any]]:
        """Rows in id order (JSON columns decoded): all columns or `columns`; of one split; with ids in
        (after_id, max_id]; only those with a label (`g` and `z_cam` set) when `labelled`; without the stop
        reasons in `exclude_reasons`; the first `limit`."""
        unknown = [c for c in columns or () if c != "id" and c not in COLUMNS]
        if unknown:
            raise ValueError(f"no such record columns: {unknown}")
        sql = f"SELECT {', '.join(columns) if columns else '*'} FROM records WHERE id > ?"
        args: list[Any] = [int(after_id)]
        if labelled:
            sql += " AND z_cam IS NOT NULL AND g_u IS NOT NULL"
        if split is not None:
            sql += " AND split = ?"
            args.append(split)
        if max_id is not None:
            sql += " AND id <= ?"
            args.append(int(max_id))
        if exclude_reasons:
            sql += f" AND reason NOT IN ({', '.join('?' * len(exclude_reasons))})"
            args += list(exclude_reasons)
        sql += " ORDER BY id"
        if limit is not None:
            sql += f" LIMIT {int(limit)}"
        with self.lock:
            rows = self._conn.execute(sql, args).fetchall()
        return [decode_row(r) for r in rows]

    def records(self, split: str | None = None, after_id: int = 0, **filters) -> Iterator[Record]:
        """Records in id order (`rows`' filters), images loaded on demand."""
        for row in self.rows(split=split, after_id=after_id, **filters):
            yield Record(self.root, row)

    def next_record(self, after_id: int = 0) -> Record | None:
        """The first record with an id above `after_id`, or None at the end."""
        rows = self.rows(after_id=after_id, limit=1)
        return Record(self.root, rows[0]) if rows else None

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

    # ------------------------------------------------------------------------------------ checks
    def missing_committed(self) -> tuple[int, str] | None:
        """(how many, why) when the checkpoint counts committed records the database no longer has."""
        cp = self._checkpoint.read()
        if cp is None:
            return None
        count, last = self._db.execute("SELECT COUNT(*), COALESCE(MAX(id), 0) FROM records").fetchone()
        if count >= cp[0] and last >= cp[1]:
            return None
        return cp[0] - count, (f"the checkpoint counts {cp[0]} committed records up to id {cp[1]}, the database "
                               f"has {count} up to id {last}")

    def verify(self) -> list[str]:
        """Problems found (empty when every record is complete); see `store.verify.verify`."""
        return verify(self)

    def unreferenced_files(self) -> list[str]:
        """Files under frames/ that no record names; see `store.verify.unreferenced_files`."""
        return unreferenced_files(self)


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
