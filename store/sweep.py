"""What a writer may touch before it writes: the directory check and the sweep of what a killed writer left."""

from __future__ import annotations

import os
from pathlib import Path

from store.checkpoint import Checkpoint
from store.errors import StoreError
from store.layout import DB_NAME, LAYOUT, OWN_TMP, QUARANTINE, RECOVERING_NAME, frame_files


def check_not_recovering(root: Path) -> None:
    """Refuse a store whose `cell data recover` was cut off: its database may be behind its frames."""
    if (root / RECOVERING_NAME).exists():
        raise StoreError(f"{root}: a `cell data recover` was cut off before it finished, so the database may lack "
                         f"records its frames hold; nothing was written: run `cell data recover {root}` again")


def foreign_names(root: Path) -> list[str]:
    """The names at the top of `root` that no store has (a store's own, a set-aside database, temporaries)."""
    return sorted(p.name for p in root.iterdir() if p.name not in LAYOUT and not p.name.startswith(".control.sock.")
                  and not p.name.startswith(f"{DB_NAME}.damaged-"))


def check_new_store_dir(root: Path) -> None:
    """Refuse, touching nothing, a directory without a usable database that is not empty or not ours."""
    if root.exists() and not root.is_dir():
        raise StoreError(f"{root}: not a directory")
    if not root.exists():
        return
    n_frames = len(frame_files(root)) + len(frame_files(root / QUARANTINE))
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
    foreign = foreign_names(root)
    if foreign:
        raise StoreError(f"{root}: not a dataset store and not empty (it holds {', '.join(foreign[:3])}"
                         f"{', ...' if len(foreign) > 3 else ''}): give a new or empty directory")


def sweep_orphans(root: Path, known: set[str]) -> dict[str, int]:
    """Tidy what a killed writer left (call it under the writer lock; `known` holds every frame_file a
    row names): delete its own temporaries (never committed), move every other file no row names to
    quarantine/ (a frame renamed into place but not yet committed, or a file that is not ours), keeping
    its path."""
    swept = {"deleted_tmp": 0, "quarantined": 0}
    for path in frame_files(root):
        rel = str(path.relative_to(root))
        if rel in known:
            continue
        if OWN_TMP.match(path.name) and path.is_file():
            path.unlink()
            swept["deleted_tmp"] += 1
            continue
        dest = root / QUARANTINE / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        while dest.exists():
            dest = dest.with_name(dest.name + ".1")
        os.replace(path, dest)
        swept["quarantined"] += 1
    return swept
