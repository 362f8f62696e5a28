"""Writing a store: SQLite (WAL) metadata plus one atomically written frame file per attempt.

The format and the argument for why a kill -9 at any instant leaves every record complete or absent are
in docs/store.md. In short: frame file first (temp name, fsync, rename, fsync dir), then the row in one
committed transaction; a record exists exactly when its row does. One writer at a time holds an exclusive
lock on the store; it deletes only its own temporaries, moves any other stray file to `quarantine/`, and
never writes to a directory whose database is missing or damaged. Each frame file carries its record's
metadata, so `recover` can rebuild rows, and a separately fsynced checkpoint counts committed records, so
a database that lost some is detected.
"""

from __future__ import annotations

import io
import json
import shutil
import sqlite3
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from store.errors import DiskFull, StoreError, is_disk_full
from store.files import atomic_write_bytes, sha256_bytes
from store.frame_io import lost_frames
from store.layout import DB_NAME, FRAMES, MAX_FRAME_PIXELS, frame_file
from store.lock import WriterLock
from store.reader import StoreReader, check_format, connect_readonly
from store.record import COLUMNS, FORMAT_VERSION, REQUIRED_META, Poke, encode_row, jsonable
from store.splits import split_for_episode
from store.sweep import check_new_store_dir, check_not_recovering, sweep_orphans


class Store(StoreReader):
    """Append-only writer and reader of one cell's store directory. One thread at a time may use it
    (the daemon hands it from thread to thread, never shares it at once); one process at a time may
    open it for writing (`WriterLock`)."""

    def __init__(self, root: Path, conn: sqlite3.Connection, cell_id: str | None, writable: bool,
                 lock: WriterLock | None = None):
        super().__init__(root, conn)
        self.cell_id, self.writable = cell_id, writable
        self._writer_lock = lock
        self._next_id = self._count = self._last = 0
        self._checkpointing = True  # off while `recover` rebuilds: the old checkpoint stands until it is done
        self.swept: dict[str, int] = {"deleted_tmp": 0, "quarantined": 0}

    # ------------------------------------------------------------------------------------ opening
    @classmethod
    def open(cls, root: str | Path, cell_id: str | None = None, *, readonly: bool = False) -> Store:
        """Readers never write. A writer takes the store's lock first, refuses a directory whose database
        is missing or damaged (or that is somebody else's), and checks nothing committed has vanished."""
        root = Path(root)
        if readonly:
            return cls(root, connect_readonly(root), None, False)
        return cls._open_writable(root, cell_id)

    @classmethod
    def _open_writable(cls, root: Path, cell_id: str | None) -> Store:
        db_path = root / DB_NAME
        check_not_recovering(root)
        fresh = not db_path.is_file() or db_path.stat().st_size == 0
        if fresh:
            check_new_store_dir(root)
        root.mkdir(parents=True, exist_ok=True)
        lock = WriterLock(root)
        try:
            check_not_recovering(root)  # again: a recover may have been cut off while we waited
            if fresh:
                check_new_store_dir(root)  # again, now that no other writer can be adding to it
            (root / FRAMES).mkdir(exist_ok=True)
            conn = sqlite3.connect(db_path, timeout=30, isolation_level=None, check_same_thread=False)
            conn.row_factory = sqlite3.Row
            store = cls(root, conn, cell_id, True, lock)
            try:
                conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA synchronous=FULL")
                store._create_schema()
                store._check_checkpoint()
                store._check_not_behind_frames()
                store._start_writing()
            except (OSError, sqlite3.DatabaseError) as exc:
                conn.close()
                if is_disk_full(exc) or shutil.disk_usage(root).free < (1 << 20):  # SQLite may say "I/O error"
                    raise DiskFull(f"{root}: the disk is full ({exc}): free some space, then start again") from None
                if isinstance(exc, OSError):
                    raise StoreError(f"{root}: cannot open for writing ({exc.strerror or exc})") from None
                raise StoreError(f"{db_path}: damaged or not a store database ({exc}); nothing was written: "
                                 f"`cell data verify {root}` and `cell data recover {root}`") from None
            except StoreError:
                conn.close()
                raise
            store.swept = store.sweep_orphans()
            return store
        except BaseException:
            lock.release()
            raise

    def _create_schema(self) -> None:
        cols = ", ".join(f"{k} {t}" for k, t in COLUMNS.items())
        self._db.execute(f"CREATE TABLE IF NOT EXISTS records (id INTEGER PRIMARY KEY AUTOINCREMENT, {cols})")
        self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        self._db.execute("CREATE INDEX IF NOT EXISTS records_split ON records(split)")
        self._db.execute("INSERT OR IGNORE INTO meta VALUES ('format_version', ?)", (str(FORMAT_VERSION),))
        self._db.execute("INSERT OR IGNORE INTO meta VALUES ('created', ?)", (str(time.time()),))
        check_format(self._db, self.root)

    def _start_writing(self) -> None:
        """The next record's id (taken before its frame is written, so the frame can carry it) and a
        checkpoint that matches the database (older stores had none)."""
        count, last, seq = self._db.execute(
            "SELECT COUNT(*), COALESCE(MAX(id), 0), "
            "COALESCE((SELECT seq FROM sqlite_sequence WHERE name = 'records'), 0) FROM records").fetchone()
        self._next_id = max(last, seq) + 1
        self._count, self._last = count, last
        if self._checkpointing:
            self._checkpoint.write(count, last)

    def _check_checkpoint(self) -> None:
        missing = self.missing_committed()
        if missing is not None:
            raise StoreError(f"{self.root}: {missing[0]} committed records are missing from the database "
                             f"({missing[1]}); nothing was written: rebuild them with `cell data recover {self.root}`")

    def _check_not_behind_frames(self) -> None:
        """Refuse a database that lacks committed records its frames hold, before the sweep would move
        their frames to quarantine/ without a word (a database restored from a copy, say)."""
        lost = lost_frames(self.root, self.committed)
        if lost:
            raise StoreError(f"{self.root}: the database is behind its frames ({len(lost)} frame files such as "
                             f"{lost[0]} hold committed records it lacks); nothing was written: rebuild them "
                             f"with `cell data recover {self.root}`")

    def close(self) -> None:
        with self.lock:
            super().close()
            if self._writer_lock is not None:
                self._writer_lock.release()

    # --------------------------------------------------------------------------------------- meta
    def set_meta(self, key: str, value: Any) -> None:
        self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(jsonable(value))))

    # -------------------------------------------------------------------------------------- write
    def append(self, record: Poke | dict[str, Any], rgb: np.ndarray | None = None, depth: np.ndarray | None = None,
               gt_depth: np.ndarray | None = None, gt_seg: np.ndarray | None = None) -> str:
        """Store one attempt; returns its uid. When this returns, the record is durable.

        `record` is a `Poke` (which holds its images), or its column values as a dict (`Poke.columns()`,
        what `recover` and older callers pass) with the images beside it."""
        if not self.writable:
            raise StoreError(f"{self.root}: opened read-only")
        if isinstance(record, Poke):
            if any(a is not None for a in (rgb, depth, gt_depth, gt_seg)):
                raise TypeError("Store.append(poke): the images are the Poke's own, pass nothing beside it")
            meta, rgb, depth = record.columns(), record.rgb, record.depth
            gt_depth, gt_seg = record.gt_depth, record.gt_seg
        else:
            meta = record
        missing = [k for k in REQUIRED_META if k not in meta]
        unknown = set(meta) - set(COLUMNS)
        if missing or unknown:
            raise StoreError(f"record meta: missing {missing}, unknown {sorted(unknown)}")
        if rgb is None or depth is None or rgb.dtype != np.uint8 or rgb.ndim != 3 or depth.shape != rgb.shape[:2] \
                or depth.size > MAX_FRAME_PIXELS:  # what readers take a frame file to be at most
            raise StoreError(f"record images: rgb {getattr(rgb, 'shape', None)} {getattr(rgb, 'dtype', None)}, "
                             f"depth {getattr(depth, 'shape', None)}")
        uid = meta.get("uid") or uuid.uuid4().hex
        episode = int(meta["episode"])
        rel = frame_file(episode, uid)
        row = {k: jsonable(v) for k, v in meta.items()}
        row.update(id=self._next_id, uid=uid, time=row.get("time", time.time()),
                   cell_id=row.get("cell_id", self.cell_id), split=split_for_episode(episode),
                   height=depth.shape[0], width=depth.shape[1], frame_file=str(rel), y=int(row["y"]))
        if row["cell_id"] is None:
            raise StoreError("record meta: no cell_id (pass cell_id to Store.open or in meta)")
        # The frame file carries its own row (all but its hash), so `recover` can rebuild the database.
        row["frame_sha256"] = self._write_frame(rel, rgb=rgb, depth=depth.astype(np.float32, copy=False),
                                                gt_depth=gt_depth, gt_seg=gt_seg,
                                                meta=np.array(json.dumps(row)))
        self._insert(row)
        return uid

    def _insert(self, row: dict[str, Any]) -> None:
        row = encode_row(row)
        names = list(row)
        with self.lock:
            self._conn.execute(f"INSERT INTO records ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})",
                               [row[n] for n in names])
            self._next_id = max(self._next_id, row["id"]) + 1
            self._count += 1
            self._last = max(self._last, row["id"])
            if self._checkpointing:
                self._checkpoint.write(self._count, self._last)  # counted here: COUNT(*) is a scan

    def _write_frame(self, rel: Path, **arrays: np.ndarray | None) -> str:
        buf = io.BytesIO()
        np.savez(buf, **{k: v for k, v in arrays.items() if v is not None})
        data = buf.getvalue()
        final = self.root / rel
        # Its own temporary name (UID.npz.tmp): the sweep deletes exactly these.
        atomic_write_bytes(final, data, tmp=final.with_name(final.name + ".tmp"))
        return sha256_bytes(data)

    def sweep_orphans(self) -> dict[str, int]:
        """Tidy what a killed writer left, under the writer lock (see `store.sweep.sweep_orphans`)."""
        known = {r[0] for r in self._db.execute("SELECT frame_file FROM records")}
        return sweep_orphans(self.root, known)
