"""The names inside a store directory (docs/store.md, "The dataset store")."""

from __future__ import annotations

import os
import re
from pathlib import Path

DB_NAME = "store.sqlite"
FRAMES = "frames"
LOCK_NAME = "store.lock"
CHECKPOINT_NAME = "store.checkpoint"
# There while a `cell data recover` runs, and after one was cut off: the database may be behind its frames.
RECOVERING_NAME = "store.recovering"
QUARANTINE = "quarantine"
# What a store directory may hold; anything else means it is somebody else's directory.
LAYOUT = {DB_NAME, f"{DB_NAME}-wal", f"{DB_NAME}-shm", FRAMES, LOCK_NAME, CHECKPOINT_NAME, RECOVERING_NAME,
          QUARANTINE, "logs", "registry", "training", "control.sock"}
FRAME_META = "meta"  # the frame file's copy of its row (JSON), for `recover`
OWN_TMP = re.compile(r"^[0-9a-f]{32}\.npz\.tmp$")  # the writer's own temporaries: safe to delete
# The largest frame the writer writes (a camera section allows up to 4096 x 4096): rgb (3 bytes a pixel),
# depth and gt_depth (4 each), gt_seg (2), plus the row as JSON and the archive's headers. Nothing bigger
# under frames/ is read as a frame, so a planted huge file or device costs nothing.
MAX_FRAME_PIXELS = 4096 * 4096
MAX_META_BYTES = 16 << 20
MAX_FRAME_BYTES = MAX_FRAME_PIXELS * 13 + MAX_META_BYTES + (1 << 20)


def frame_file(episode: int, uid: str) -> Path:
    """Where a record's frame file lives, relative to the store directory."""
    return Path(FRAMES) / f"{int(episode):05d}" / f"{uid}.npz"


def frame_files(root: Path) -> list[Path]:
    """Every entry under DIR/frames but directories: files, and whatever else is there (a symlink, a FIFO),
    which verify and recover report. Symlinked directories are listed, never followed."""
    found, todo = [], [Path(root) / FRAMES]
    while todo:
        try:
            entries = list(os.scandir(todo.pop()))
        except (FileNotFoundError, NotADirectoryError):
            continue
        for entry in entries:
            if entry.is_dir(follow_symlinks=False):
                todo.append(Path(entry.path))
            else:
                found.append(Path(entry.path))
    return sorted(found)
