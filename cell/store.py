"""The crash-safe dataset store: SQLite (WAL) metadata plus one atomically written frame file per attempt.

The format and the argument for why a kill -9 at any instant leaves every record complete or absent are
in docs/store.md. In short: frame file first (temp name, fsync, rename, fsync dir), then the row in one
committed transaction; a record exists exactly when its row does. One writer at a time holds an exclusive
lock on the store; it deletes only its own temporaries, moves any other stray file to `quarantine/`, and
never writes to a directory whose database is missing or damaged. Each frame file carries its record's
metadata, so `recover` can rebuild rows, and a separately fsynced checkpoint counts committed records, so
a database that lost some is detected.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import os
import queue
import re
import shutil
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
LOCK_NAME = "store.lock"
CHECKPOINT_NAME = "store.checkpoint"
QUARANTINE = "quarantine"
# What a store directory may hold (docs/store.md); anything else means it is somebody else's directory.
LAYOUT = {DB_NAME, f"{DB_NAME}-wal", f"{DB_NAME}-shm", FRAMES, LOCK_NAME, CHECKPOINT_NAME, QUARANTINE,
          "logs", "registry", "training", "control.sock"}
FRAME_META = "meta"  # the frame file's copy of its row (JSON), for `recover`
_OWN_TMP = re.compile(r"^[0-9a-f]{32}\.npz\.tmp$")  # the writer's own temporaries: safe to delete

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


class StoreLocked(StoreError):
    """Another process (a running daemon) is writing this store."""


class DiskFull(StoreError):
    """The disk holding the store has no room; the record that hit it is kept and retried."""


def is_disk_full(exc: BaseException) -> bool:
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return isinstance(exc, sqlite3.OperationalError) and "full" in str(exc)


class WriterLock:
    """The store's single-writer lock: `flock` on DIR/store.lock, which names the holder's pid. The kernel
    drops a flock when its process dies, so a kill -9 never leaves a stale lock; O_CLOEXEC keeps child
    processes (the trainer) from inheriting it."""

    def __init__(self, root: Path):
        path = root / LOCK_NAME
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self.fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(self.fd)
            raise StoreLocked(f"{root}: another cell daemon (pid {holder}) is writing this store; "
                              f"stop it first (`cell stop --data {root}`)") from None
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, f"{os.getpid()}\n".encode(), 0)

    @staticmethod
    def holder(root: Path) -> int | None:
        """The pid of the process writing the store now, or None when no one holds the lock."""
        try:
            fd = os.open(Path(root) / LOCK_NAME, os.O_RDONLY | os.O_CLOEXEC)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return None
        except BlockingIOError:
            text = os.pread(fd, 32, 0).decode(errors="replace").strip()
            return int(text) if text.isdigit() else -1
        finally:
            os.close(fd)

    def release(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class Checkpoint:
    """How many records are committed and the last id, rewritten in place and fdatasync'ed after every
    commit. It lives outside the database, so a database that silently lost committed rows (a damaged
    WAL is discarded by SQLite without a word) is caught by comparing the two."""

    SIZE = 64

    def __init__(self, root: Path):
        self.path = root / CHECKPOINT_NAME
        self.fd = -1

    def read(self) -> tuple[int, int] | None:
        """(count, last_id), or None if there is none; StoreError if it cannot be read."""
        try:
            text = self.path.read_bytes()[: self.SIZE].decode("ascii").split()
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            raise StoreError(f"{self.path}: unreadable checkpoint ({exc})") from None
        if len(text) != 4 or text[:2] != ["dbp-checkpoint", "1"] or not (text[2].isdigit() and text[3].isdigit()):
            raise StoreError(f"{self.path}: damaged checkpoint")
        return int(text[2]), int(text[3])

    def write(self, count: int, last_id: int) -> None:
        if self.fd < 0:
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        line = f"dbp-checkpoint 1 {count} {last_id}".encode().ljust(self.SIZE - 1) + b"\n"
        os.pwrite(self.fd, line, 0)  # one sector: a torn write is not possible in practice
        os.fdatasync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def _frame_files(root: Path) -> list[Path]:
    """Every file under DIR/frames (a directory where a file should be is reported by verify)."""
    frames = root / FRAMES
    return sorted(p for p in frames.rglob("*") if not p.is_dir()) if frames.is_dir() else []


def _check_new_store_dir(root: Path) -> None:
    """Refuse, touching nothing, a directory without a usable database that is not empty or not ours."""
    if root.exists() and not root.is_dir():
        raise StoreError(f"{root}: not a directory")
    if not root.exists():
        return
    n_frames = len(_frame_files(root)) + len(_frame_files(root / QUARANTINE))
    db = root / DB_NAME
    what = "an empty database" if db.exists() else "no database"
    if n_frames:
        raise StoreError(f"{root}: {n_frames} frame files but {what}: refusing to write to a damaged store "
                         f"(rebuild its records with `cell data recover {root}`)")
    if (root / f"{DB_NAME}-wal").is_file() and (root / f"{DB_NAME}-wal").stat().st_size:
        raise StoreError(f"{root}: a write-ahead log but {what}: refusing to write to a damaged store")
    if (Checkpoint(root).read() or (0, 0))[0] > 0:
        raise StoreError(f"{root}: its checkpoint counts committed records but it has {what}: "
                         f"refusing to write to a damaged store")
    foreign = sorted(p.name for p in root.iterdir() if p.name not in LAYOUT and not p.name.startswith(".control.sock."))
    if foreign:
        raise StoreError(f"{root}: not a dataset store and not empty (it holds {', '.join(foreign[:3])}"
                         f"{', ...' if len(foreign) > 3 else ''}): give a new or empty directory")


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
            return {k: npz[k] for k in npz.files if k != FRAME_META}


class Store:
    """Append-only writer and reader of one cell's store directory. One thread at a time may use it
    (the daemon hands it from thread to thread, never shares it at once); one process at a time may
    open it for writing (`WriterLock`)."""

    def __init__(self, root: Path, conn: sqlite3.Connection, cell_id: str | None, writable: bool,
                 lock: WriterLock | None = None):
        self.root, self._conn, self.cell_id, self.writable = root, conn, cell_id, writable
        self.lock = threading.RLock()
        self._writer_lock = lock
        self._checkpoint = Checkpoint(root)
        self._next_id = self._count = self._last = 0
        self.swept: dict[str, int] = {"deleted_tmp": 0, "quarantined": 0}

    @property
    def _db(self):
        return _Locked(self._conn, self.lock)

    # ------------------------------------------------------------------------------------ opening
    @classmethod
    def open(cls, root: str | Path, cell_id: str | None = None, *, readonly: bool = False) -> "Store":
        """Readers never write. A writer takes the store's lock first, refuses a directory whose database
        is missing or damaged (or that is somebody else's), and checks nothing committed has vanished."""
        root = Path(root)
        return cls._open_readonly(root) if readonly else cls._open_writable(root, cell_id)

    @classmethod
    def _open_readonly(cls, root: Path) -> "Store":
        db_path = root / DB_NAME
        if not db_path.is_file():
            hint = f"; `cell data recover {root}` rebuilds it from the frame files" if _frame_files(root) else ""
            raise StoreError(f"{root}: not a dataset store (no {DB_NAME}){hint}")
        # mode=ro still needs to create the WAL index beside the database; on a read-only directory or
        # medium that fails, and immutable=1 (no locking, no WAL) is the way to read it.
        for uri in (f"file:{db_path}?mode=ro", f"file:{db_path}?immutable=1"):
            conn = sqlite3.connect(uri, uri=True, timeout=30, check_same_thread=False)
            conn.row_factory = sqlite3.Row
            store = cls(root, conn, None, False)
            try:
                store._init_schema(readonly=True)
                return store
            except sqlite3.OperationalError as exc:
                conn.close()
                error = exc
                if "unable to open" not in str(exc) and "readonly" not in str(exc):
                    break
            except sqlite3.DatabaseError as exc:
                conn.close()
                error = exc
                break
        hint = f"; `cell data recover {root}` rebuilds it from the frame files" if _frame_files(root) else ""
        raise StoreError(f"{db_path}: damaged or not a store database ({error}){hint}")

    @classmethod
    def _open_writable(cls, root: Path, cell_id: str | None) -> "Store":
        db_path = root / DB_NAME
        fresh = not db_path.is_file() or db_path.stat().st_size == 0
        if fresh:
            _check_new_store_dir(root)
        root.mkdir(parents=True, exist_ok=True)
        lock = WriterLock(root)
        try:
            if fresh:
                _check_new_store_dir(root)  # again, now that no other writer can be adding to it
            (root / FRAMES).mkdir(exist_ok=True)
            conn = sqlite3.connect(db_path, timeout=30, isolation_level=None, check_same_thread=False)
            conn.row_factory = sqlite3.Row
            store = cls(root, conn, cell_id, True, lock)
            try:
                conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA synchronous=FULL")
                store._init_schema(readonly=False)
                store._check_checkpoint()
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

    def _start_writing(self) -> None:
        """The next record's id (taken before its frame is written, so the frame can carry it) and a
        checkpoint that matches the database (older stores had none)."""
        count, last, seq = self._db.execute(
            "SELECT COUNT(*), COALESCE(MAX(id), 0), "
            "COALESCE((SELECT seq FROM sqlite_sequence WHERE name = 'records'), 0) FROM records").fetchone()
        self._next_id = max(last, seq) + 1
        self._count, self._last = count, last
        self._checkpoint.write(count, last)

    def _check_checkpoint(self) -> None:
        missing = self.missing_committed()
        if missing is not None:
            raise StoreError(f"{self.root}: {missing[0]} committed records are missing from the database "
                             f"({missing[1]}); nothing was written: rebuild them with `cell data recover {self.root}`")

    def close(self) -> None:
        with self.lock:
            self._conn.close()
            self._checkpoint.close()
            if self._writer_lock is not None:
                self._writer_lock.release()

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
        row = {k: _jsonable(v) for k, v in meta.items()}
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
        row = dict(row)
        for k in JSON_COLUMNS & set(row):
            row[k] = json.dumps(row[k])
        names = list(row)
        with self.lock:
            self._conn.execute(f"INSERT INTO records ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})",
                               [row[n] for n in names])
            self._next_id = max(self._next_id, row["id"]) + 1
            self._count += 1
            self._last = max(self._last, row["id"])
            self._checkpoint.write(self._count, self._last)  # counted here: COUNT(*) is a scan

    def _write_frame(self, rel: Path, **arrays: np.ndarray | None) -> str:
        buf = io.BytesIO()
        np.savez(buf, **{k: v for k, v in arrays.items() if v is not None})
        data = buf.getvalue()
        final = self.root / rel
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(final.name + ".tmp")
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        except OSError:
            tmp.unlink(missing_ok=True)  # our own partial temporary (a full disk, say)
            raise
        _fsync_dir(final.parent)
        return hashlib.sha256(data).hexdigest()

    def sweep_orphans(self) -> dict[str, int]:
        """Tidy what a killed writer left, under the writer lock: delete its own temporaries (never
        committed), move every other file that no row names to quarantine/ (a frame renamed into place but
        not yet committed, or a file that is not ours), keeping its path."""
        known = {r[0] for r in self._db.execute("SELECT frame_file FROM records")}
        swept = {"deleted_tmp": 0, "quarantined": 0}
        for path in _frame_files(self.root):
            rel = str(path.relative_to(self.root))
            if rel in known:
                continue
            if _OWN_TMP.match(path.name) and path.is_file():
                path.unlink()
                swept["deleted_tmp"] += 1
                continue
            dest = self.root / QUARANTINE / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            while dest.exists():
                dest = dest.with_name(dest.name + ".1")
            os.replace(path, dest)
            swept["quarantined"] += 1
        return swept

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
        """Problems found (empty when every record is complete): integrity, files, hashes, and committed
        records the database has lost (against the checkpoint)."""
        problems = []
        try:
            check = self._db.execute("PRAGMA integrity_check").fetchone()[0]
            records = list(self.records())
        except sqlite3.DatabaseError as exc:
            return [f"database: damaged ({exc}): `cell data recover {self.root}` rebuilds it from the frame files"]
        if check != "ok":
            problems.append(f"database: {check}")
        try:
            missing = self.missing_committed()
        except StoreError as exc:
            missing = None
            problems.append(str(exc))
        if missing is not None:
            problems.append(f"{missing[0]} committed records are missing from the database ({missing[1]}): "
                            f"`cell data recover {self.root}` rebuilds them from the frame files")
        for rec in records:
            path = self.root / rec.frame_file
            try:
                digest = hashlib.sha256(path.read_bytes()).hexdigest()
            except FileNotFoundError:
                problems.append(f"record {rec.id} ({rec.uid}): frame file {rec.frame_file} is missing")
                continue
            except OSError as exc:
                problems.append(f"record {rec.id} ({rec.uid}): frame file {rec.frame_file} cannot be read "
                                f"({exc.strerror or exc})")
                continue
            if digest != rec.frame_sha256:
                problems.append(f"record {rec.id} ({rec.uid}): frame file {rec.frame_file} does not match its hash")
        return problems

    def unreferenced_files(self) -> list[str]:
        """Files under frames/ that no record names (relative paths): what a kill between a frame's rename
        and its row's commit leaves, until the next writer moves it to quarantine/; or somebody else's."""
        try:
            known = {r[0] for r in self._db.execute("SELECT frame_file FROM records")}
        except sqlite3.DatabaseError:
            known = set()
        return [rel for rel in (str(p.relative_to(self.root)) for p in _frame_files(self.root)) if rel not in known]


def recover(root: str | Path) -> dict[str, Any]:
    """Rebuild rows from the frame files' own metadata (`cell data recover`): for every frame file under
    frames/ or quarantine/ whose uid the database lacks. A database that cannot be read is set aside as
    store.sqlite.damaged-TIME (never deleted) and a new one built. Takes the writer lock, so it refuses
    while a daemon runs. Returns counts: recovered, present, no_metadata (older frames), unreadable."""
    root = Path(root)
    if not (root / FRAMES).is_dir():
        raise StoreError(f"{root}: not a dataset store (no {FRAMES}/ folder)")
    lock = WriterLock(root)
    try:
        counts: dict[str, Any] = {"recovered": 0, "present": 0, "no_metadata": 0, "unreadable": 0,
                                  "damaged_database": _set_aside_if_damaged(root)}
        (root / CHECKPOINT_NAME).unlink(missing_ok=True)  # rewritten from what the database then holds
        with _open_for_recovery(root, lock) as store:
            known = {r[0] for r in store._db.execute("SELECT uid FROM records")}
            ids = {r[0] for r in store._db.execute("SELECT id FROM records")}
            for path in _frame_files(root) + _frame_files(root / QUARANTINE):
                if path.suffix != ".npz":
                    continue
                try:
                    with np.load(path) as npz:
                        row = json.loads(str(npz[FRAME_META])) if FRAME_META in npz.files else None
                except (OSError, ValueError, EOFError):  # one bad file must not stop the others
                    counts["unreadable"] += 1
                    continue
                if row is None:
                    counts["no_metadata"] += 1
                elif row["uid"] in known:
                    counts["present"] += 1
                elif _restore_frame(root, path, row):
                    if row["id"] in ids:
                        row["id"] = store._next_id
                    store._insert(row)
                    known.add(row["uid"])
                    ids.add(row["id"])
                    counts["recovered"] += 1
                else:
                    counts["unreadable"] += 1
            counts["records"] = len(store)
        return counts
    finally:
        lock.release()


def _set_aside_if_damaged(root: Path) -> str | None:
    """Rename an unreadable database (and its WAL) to store.sqlite.damaged-TIME; returns that name."""
    db = root / DB_NAME
    if not db.is_file() or not db.stat().st_size:
        return None
    try:
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            ok = conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            conn.execute("SELECT uid FROM records LIMIT 1").fetchall()
        finally:
            conn.close()
    except sqlite3.DatabaseError:
        ok = False
    if ok:
        return None
    aside = f"{db}.damaged-{int(time.time())}"
    for suffix in ("", "-wal", "-shm"):
        if Path(str(db) + suffix).exists():
            os.replace(str(db) + suffix, aside + suffix)
    return aside


def _restore_frame(root: Path, path: Path, row: dict[str, Any]) -> bool:
    """Put a recovered frame file back where its row says, and fill in its hash; False if it cannot."""
    dest = root / row["frame_file"]
    if path != dest:
        if dest.exists():
            return False
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, dest)
    row["frame_sha256"] = hashlib.sha256(dest.read_bytes()).hexdigest()
    return True


def _open_for_recovery(root: Path, lock: WriterLock) -> "Store":
    """A writable store on a directory that has frames but perhaps no database (what recover rebuilds)."""
    conn = sqlite3.connect(root / DB_NAME, timeout=30, isolation_level=None, check_same_thread=False)
    conn.row_factory = sqlite3.Row
    store = Store(root, conn, None, True, lock)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=FULL")
    store._init_schema(readonly=False)
    store._start_writing()
    return store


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
    records silently. A full disk is not an error: the record that hit it is kept and retried every
    `retry_s` while `disk_full` says why, so the daemon can pause until space is back.
    """

    def __init__(self, store: Store, max_pending: int = 64, retry_s: float = 2.0):
        self.store, self.retry_s = store, retry_s
        self._q: queue.Queue = queue.Queue(maxsize=max_pending)
        self._error: BaseException | None = None
        self.disk_full: str | None = None
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="store-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    self._append(item)
            except BaseException as exc:  # kept for the loop's thread to raise
                self._error = exc
            finally:
                self._q.task_done()

    def _append(self, item) -> None:
        while True:
            try:
                self.store.append(*item[0], **item[1])
                self.disk_full = None
                return
            except (OSError, sqlite3.OperationalError) as exc:
                if not is_disk_full(exc):
                    raise
                self.disk_full = f"disk full writing to {self.store.root} ({exc}); {self.pending} records kept in memory"
                if self._closing.wait(self.retry_s):
                    raise DiskFull(f"{self.store.root}: disk full, {self.pending} records could not be written "
                                   f"before the cell stopped") from None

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

    def close(self, disk_full_grace_s: float = 10.0) -> None:
        """Flush and stop. With the disk still full after the grace period, the records still in memory
        cannot be kept: this raises DiskFull saying how many."""
        if self.disk_full is not None:
            deadline = time.monotonic() + disk_full_grace_s
            while self.disk_full is not None and time.monotonic() < deadline:
                time.sleep(0.1)
            if self.disk_full is not None:
                self._closing.set()
        self._q.put(None)
        self._q.join()
        self._thread.join(timeout=10)
        self._raise()
