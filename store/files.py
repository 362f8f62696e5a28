"""Durable file writes: a reader (or a crash) sees the old file or the new one, never half of either.

Write under a temporary name, fsync it, rename it into place (atomic on POSIX), fsync the folder so the
rename itself survives a power cut. The store writes its frame files this way; the model registry and
training checkpoints use the same helpers.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
from pathlib import Path
from typing import BinaryIO


def fsync_dir(path: str | Path) -> None:
    """Make a rename or a new name in `path` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes, tmp: str | Path | None = None) -> None:
    """Write via a temporary name (`tmp`, by default `.NAME.PID.tmp` beside it), fsync, rename, fsync the
    folder. A write that fails (a full disk, say) removes its own partial temporary and raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tmp) if tmp is not None else path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: str | Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, default=str) + "\n").encode())


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def inside(root: str | Path, rel) -> Path | None:
    """`root / rel` when `rel`, a path read from somewhere untrusted (a record, a frame's metadata, a
    registry file), is a relative path naming something inside `root` once every `..` and symlink is
    resolved; None when it is not (absolute, escaping, `root` itself, not a string). The one path check:
    every path the store (or the model registry) reads from a file goes through it before it is used."""
    if not isinstance(rel, (str, Path)) or not str(rel) or "\0" in str(rel) or os.path.isabs(rel):
        return None
    base = os.path.realpath(root)
    target = os.path.realpath(os.path.join(base, rel))
    if target == base or os.path.commonpath([base, target]) != base:
        return None
    return Path(root) / rel


_KINDS = [(stat.S_ISLNK, "a symbolic link"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory")]


def open_regular(path: str | Path, max_bytes: int | None = None) -> BinaryIO:
    """Open for reading only a regular file of at most `max_bytes`: never follows a symlink, never blocks
    on a FIFO, never reads a device. OSError (with a strerror saying what it is) otherwise."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise OSError(errno.ELOOP, "a symbolic link, not a regular file", str(path)) from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            what = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
            raise OSError(errno.EINVAL, f"{what}, not a regular file", str(path))
        if max_bytes is not None and st.st_size > max_bytes:
            raise OSError(errno.EFBIG, f"{st.st_size} bytes, more than a frame file can be ({max_bytes})", str(path))
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | Path, max_bytes: int) -> bytes:
    """The whole of a regular file of at most `max_bytes` (see `open_regular`), even if it grows meanwhile."""
    with open_regular(path, max_bytes) as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise OSError(errno.EFBIG, f"more than {max_bytes} bytes", str(path))
    return data


def sha256_file(path: str | Path, max_bytes: int | None = None) -> str:
    """SHA-256 of a regular file (see `open_regular`), read in chunks: memory stays small however big it is."""
    h, n = hashlib.sha256(), 0
    with open_regular(path, max_bytes) as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
            n += len(chunk)
            if max_bytes is not None and n > max_bytes:
                raise OSError(errno.EFBIG, f"more than {max_bytes} bytes", str(path))
    return h.hexdigest()
