"""Checking a store (`cell data verify`): every record complete, nothing committed lost, no stray files."""

from __future__ import annotations

import sqlite3

from store.errors import StoreError
from store.files import sha256_file
from store.frame_io import frame_path, lost_frames
from store.layout import MAX_FRAME_BYTES, RECOVERING_NAME, frame_files


def verify(store) -> list[str]:
    """Problems found in an open store (empty when every record is complete): integrity, files, hashes,
    committed records the database has lost (against the checkpoint, and against the frames that hold
    them), a recover cut off. Frame files are read only when they are regular files inside the store."""
    problems = []
    try:
        check = store._db.execute("PRAGMA integrity_check").fetchone()[0]
        records = list(store.records())
    except sqlite3.DatabaseError as exc:
        return [f"database: damaged ({exc}): `cell data recover {store.root}` rebuilds it from the frame files"]
    if check != "ok":
        problems.append(f"database: {check}")
    if (store.root / RECOVERING_NAME).exists():
        problems.append(f"a `cell data recover` was cut off before it finished ({RECOVERING_NAME}): the database "
                        f"may lack records its frames hold: run `cell data recover {store.root}` again")
    try:
        missing = store.missing_committed()
    except StoreError as exc:
        missing = None
        problems.append(str(exc))
    if missing is not None:
        problems.append(f"{missing[0]} committed records are missing from the database ({missing[1]}): "
                        f"`cell data recover {store.root}` rebuilds them from the frame files")
    lost = lost_frames(store.root, store.committed)
    if lost:
        problems.append(f"{len(lost)} frame files such as {lost[0]} hold committed records the database lacks: "
                        f"`cell data recover {store.root}` rebuilds them")
    for rec in records:
        where = f"record {rec.id} ({rec.uid}): frame file {str(rec.frame_file)[:200]}"
        path = frame_path(store.root, rec.frame_file)
        if path is None:
            problems.append(f"{where} is outside the store's frames/ folder (or a symlink out of it): not read")
            continue
        try:
            digest = sha256_file(path, MAX_FRAME_BYTES)
        except FileNotFoundError:
            problems.append(f"{where} is missing")
            continue
        except OSError as exc:
            problems.append(f"{where} cannot be read ({exc.strerror or exc})")
            continue
        if digest != rec.frame_sha256:
            problems.append(f"{where} does not match its hash")
    return problems


def unreferenced_files(store) -> list[str]:
    """Files under frames/ that no record names (relative paths): what a kill between a frame's rename
    and its row's commit leaves, until the next writer moves it to quarantine/; or somebody else's."""
    try:
        known = {r[0] for r in store._db.execute("SELECT frame_file FROM records")}
    except sqlite3.DatabaseError:
        known = set()
    return [rel for rel in (str(p.relative_to(store.root)) for p in frame_files(store.root)) if rel not in known]
