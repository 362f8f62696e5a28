"""Rebuilding a store's rows from its frame files (`cell data recover`), with the cell stopped.

Restartable at any instant: `store.recovering` is written (fsynced) before anything is touched and removed
only once every row is rebuilt and the new checkpoint written, and the old checkpoint stays until then. So
a recover killed half-way leaves a store that `verify` fails and no writer opens (`cell run` says to run
recover again), never one whose checkpoint vouches for a partial database.
"""

from __future__ import annotations

import os
import sqlite3
import time
from pathlib import Path
from typing import Any

from store.checkpoint import Checkpoint
from store.errors import StoreError
from store.files import fsync_dir, sha256_file
from store.frame_io import meta_problem, read_meta
from store.layout import DB_NAME, FRAMES, MAX_FRAME_BYTES, QUARANTINE, RECOVERING_NAME, frame_files
from store.lock import WriterLock
from store.reader import connect_readonly
from store.sweep import foreign_names
from store.writer import Store


def recover(root: str | Path) -> dict[str, Any]:
    """Rebuild rows from the frame files' own metadata (`cell data recover`): for every frame file under
    frames/ or quarantine/ whose uid the database lacks. A database that cannot be read is set aside as
    store.sqlite.damaged-TIME (never deleted) and a new one built. Refuses, writing nothing, a directory
    that is not recognisably a store, and while a daemon runs (the writer lock). A frame whose metadata
    names a path outside the store, and anything under frames/ that is not a regular file, is reported in
    `problems` and left where it is. Returns counts: recovered, present, no_metadata (older frames),
    unreadable, refused, records, not_rebuilt (counted by the old checkpoint but not found), problems."""
    root = Path(root)
    check_recoverable(root)
    try:
        return _recover(root)
    except (OSError, sqlite3.OperationalError) as exc:  # a read-only or failing medium: one line, nothing lost
        why = f"{exc.strerror or exc}{f': {exc.filename}' if getattr(exc, 'filename', None) else ''}" \
            if isinstance(exc, OSError) else str(exc)
        raise StoreError(f"{root}: cannot recover here ({why}); nothing was lost: run it again where the store "
                         f"can be written") from None


def check_recoverable(root: Path) -> None:
    """StoreError, touching nothing, unless `root` is recognisably a store: a database of ours, a recover
    under way, or (in a directory holding nothing that is not a store's) a frame file carrying a record."""
    if not root.is_dir():
        raise StoreError(f"{root}: {'not a directory' if root.exists() else 'no such directory'}")
    if not (root / FRAMES).is_dir():
        raise StoreError(f"{root}: not a dataset store (no {FRAMES}/ folder)")
    if (root / RECOVERING_NAME).exists():
        return
    try:
        connect_readonly(root).close()
        return
    except StoreError:
        pass
    foreign = foreign_names(root)
    if foreign:
        raise StoreError(f"{root}: not a dataset store (it holds {', '.join(foreign[:3])}"
                         f"{', ...' if len(foreign) > 3 else ''}, and no {DB_NAME} of ours); nothing was written")
    if not any(_carries_a_record(root, p) for p in frame_files(root) + frame_files(root / QUARANTINE)):
        raise StoreError(f"{root}: not recognisably a dataset store (no {DB_NAME} of ours, and no file under "
                         f"{FRAMES}/ carries a record's metadata); nothing was written")


def _carries_a_record(root: Path, path: Path) -> bool:
    try:
        row = read_meta(path) if path.suffix == ".npz" else None
    except (OSError, ValueError, EOFError):
        return False
    return row is not None and meta_problem(root, path, row) is None


def _recover(root: Path) -> dict[str, Any]:
    lock = WriterLock(root)
    try:
        _mark_recovering(root)
        counts: dict[str, Any] = {"recovered": 0, "present": 0, "no_metadata": 0, "unreadable": 0, "refused": 0,
                                  "problems": [], "damaged_database": _set_aside_if_damaged(root)}
        try:
            before = Checkpoint(root).read()  # what was committed, by its count
        except StoreError:
            before = None  # damaged: rewritten below
        with _open_for_recovery(root, lock) as store:
            known = {r[0] for r in store._db.execute("SELECT uid FROM records")}
            ids = {r[0] for r in store._db.execute("SELECT id FROM records")}
            for path in frame_files(root) + frame_files(root / QUARANTINE):
                if path.suffix == ".npz":
                    _recover_one(store, path, known, ids, counts)
            counts["records"] = len(store)
            # Only now, with every row rebuilt, does a checkpoint vouch for the database (and the store run).
            store._checkpoint.write(store._count, store._last)
            (root / RECOVERING_NAME).unlink()
            fsync_dir(root)
        counts["not_rebuilt"] = max(0, before[0] - counts["records"]) if before else 0
        return counts
    finally:
        lock.release()


def _recover_one(store: Store, path: Path, known: set[str], ids: set[int], counts: dict[str, Any]) -> None:
    """Rebuild the row one frame file carries, unless it is present, or not ours to trust (reported)."""
    root = store.root
    rel = path.relative_to(root)
    try:
        row = read_meta(path)
    except (OSError, ValueError, EOFError) as exc:  # one bad file must not stop the others
        counts["unreadable"] += 1
        counts["problems"].append(f"{rel}: {getattr(exc, 'strerror', None) or exc}: left where it is")
        return
    if row is None:
        counts["no_metadata"] += 1
        return
    problem = meta_problem(root, path, row)
    if problem is not None:
        counts["refused"] += 1
        counts["problems"].append(f"{rel}: {problem}: left where it is")
        return
    if row["uid"] in known:
        counts["present"] += 1
        return
    dest = root / row["frame_file"]  # checked by meta_problem: under frames/, where the writer puts it
    if path != dest:
        if os.path.lexists(dest):
            counts["unreadable"] += 1
            counts["problems"].append(f"{rel}: {row['frame_file']} is in the way: left where it is")
            return
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, dest)
    row["frame_sha256"] = sha256_file(dest, MAX_FRAME_BYTES)
    if row["id"] in ids:
        row["id"] = store._next_id
    try:
        store._insert(row)
    except (sqlite3.InterfaceError, sqlite3.IntegrityError, OverflowError, TypeError, ValueError) as exc:
        counts["refused"] += 1
        counts["problems"].append(f"{row['frame_file']}: its metadata cannot be stored ({exc})")
        return
    known.add(row["uid"])
    ids.add(row["id"])
    counts["recovered"] += 1


def _mark_recovering(root: Path) -> None:
    """store.recovering, durable before anything is changed: until it is gone no writer opens the store."""
    fd = os.open(root / RECOVERING_NAME, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        os.pwrite(fd, f"cell data recover, pid {os.getpid()}, started {time.time():.0f}\n".encode(), 0)
        os.fsync(fd)
    finally:
        os.close(fd)
    fsync_dir(root)


def _set_aside_if_damaged(root: Path) -> str | None:
    """Rename an unreadable database, or a WAL left without its database, to store.sqlite.damaged-TIME
    (never deleted); returns that name. The WAL goes first: a database read without it is still whole."""
    db = root / DB_NAME
    wal = root / f"{DB_NAME}-wal"
    if not db.is_file() or not db.stat().st_size:
        ok = not (wal.is_file() and wal.stat().st_size)  # SQLite would replay an orphan WAL into a new database
    else:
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
    stamp = aside = f"{db}.damaged-{int(time.time())}"
    n = 1
    while any(os.path.lexists(aside + suffix) for suffix in ("", "-wal", "-shm")):  # one set aside this second
        aside, n = f"{stamp}-{n}", n + 1
    for suffix in ("-wal", "-shm", ""):
        if Path(str(db) + suffix).exists():
            os.replace(str(db) + suffix, aside + suffix)
    fsync_dir(root)
    return aside


def _open_for_recovery(root: Path, lock: WriterLock) -> Store:
    """A writable store on a directory that has frames but perhaps no database (what recover rebuilds),
    which leaves the checkpoint alone until the rebuild is complete."""
    conn = sqlite3.connect(root / DB_NAME, timeout=30, isolation_level=None, check_same_thread=False)
    conn.row_factory = sqlite3.Row
    store = Store(root, conn, None, True, lock)
    store._checkpointing = False
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=FULL")
    store._create_schema()
    store._start_writing()
    return store
