"""Reading frame files found on disk or named by a row, which may be hostile: only regular files inside
the store (no symlinks, FIFOs or devices), no bigger than a frame can be, their metadata checked before
any of it is trusted (`recover` and the writer's open act on it)."""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from store.files import inside, open_regular
from store.layout import FRAME_META, FRAMES, MAX_FRAME_BYTES, MAX_META_BYTES, frame_file, frame_files
from store.record import COLUMNS, REQUIRED_META


def frame_path(root: Path, rel) -> Path | None:
    """DIR/rel when `rel` (a row's or a frame's `frame_file`) names a file under DIR/frames; else None."""
    path = inside(root, rel)
    return path if path is not None and inside(root / FRAMES, os.path.relpath(path, root / FRAMES)) else None


def open_frame(path: Path):
    """A frame file opened for reading (see `store.files.open_regular`), bounded by `MAX_FRAME_BYTES`."""
    return open_regular(path, MAX_FRAME_BYTES)


def read_meta(path: Path) -> Any:
    """The row a frame file carries (decoded JSON, not yet checked: see `meta_problem`), or None for a
    frame written before rows were stored in frames. OSError or ValueError when it cannot be read."""
    with open_frame(path) as f:
        if f.read(4) not in (b"PK\x03\x04", b"PK\x05\x06"):
            raise ValueError("not a frame archive (.npz)")
        f.seek(0)
        try:
            with np.load(f) as npz:
                return _meta_of(npz)
        except (zipfile.BadZipFile, KeyError) as exc:
            raise ValueError(f"a damaged archive ({exc})") from None


def _meta_of(npz) -> Any:
    if FRAME_META not in npz.files:
        return None
    if npz.zip.getinfo(f"{FRAME_META}.npy").file_size > MAX_META_BYTES:
        raise ValueError(f"its metadata is over {MAX_META_BYTES} bytes")
    meta = npz[FRAME_META]
    if meta.dtype.kind != "U" or meta.ndim != 0:
        raise ValueError("its metadata is not a string")
    return json.loads(str(meta))


def meta_problem(root: Path, path: Path, row: Any) -> str | None:
    """Why the row a frame file carries cannot be a record of this store (None when it can): not a row,
    a frame path outside the store (`../escaped/pwn.npz`, an absolute path), or one that is not where the
    writer would put this record."""
    if not isinstance(row, dict):
        return "its metadata is not a record"
    missing = [k for k in ("id", "uid", "frame_file", *REQUIRED_META) if k not in row]
    unknown = sorted(set(row) - set(COLUMNS) - {"id"})
    if missing or unknown:
        return f"its metadata is not a record (missing {missing}, unknown {unknown})"
    if not isinstance(row["id"], int) or isinstance(row["id"], bool) or row["id"] < 1 \
            or not isinstance(row["episode"], int) or isinstance(row["episode"], bool) or row["episode"] < 0 \
            or not isinstance(row["uid"], str):
        return "its metadata has a bad id, uid or episode"
    if frame_path(root, row["frame_file"]) is None:
        return f"its metadata names a frame file outside the store ({str(row['frame_file'])[:200]!r})"
    if row["frame_file"] != str(frame_file(row["episode"], row["uid"])):
        return f"its metadata's frame file {row['frame_file']!r} is not where its record's would be"
    return None


def lost_frames(root: Path, committed: Callable[[], tuple[set[str], int]]) -> list[str]:
    """Frame files under frames/ that hold committed records the database lacks: a database behind its
    frames, whose sweep would hide them in quarantine/; `recover` rebuilds them. `committed()` gives the
    database's uids and the highest id it has given out. A frame is a candidate when it carries a valid row
    of its own, in the place that row names, with a uid no row has. A writer has at most one such frame in
    flight (a kill leaves it before its commit), and it has the next id: every other candidate is lost."""
    known, _ = committed()
    candidates = []
    for path in frame_files(root):
        if path.suffix != ".npz" or path.stem in known:
            continue
        try:
            row = read_meta(path)
        except (OSError, ValueError, EOFError):
            continue
        if row is not None and meta_problem(root, path, row) is None and row["uid"] not in known \
                and row["frame_file"] == str(path.relative_to(root)):
            candidates.append(row)
    if not candidates:
        return []
    known, given_out = committed()  # again: a running writer may have committed some since
    candidates = [row for row in candidates if row["uid"] not in known]
    return [row["frame_file"] for row in candidates if len(candidates) > 1 or row["id"] != given_out + 1]
