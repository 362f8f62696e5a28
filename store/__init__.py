"""The dataset store: the `Poke` record and its crash-safe home on disk (docs/store.md).

    store/record.py        Poke, the `records` columns, FORMAT_VERSION, PokeExtra (the known keys of extra)
    store/splits.py        the split rules: test (split_for_episode, stored) and validation (split_of, at read time)
    store/layout.py        the names inside a store directory
    store/files.py         atomic writes and fsync (also used by model/ for models and checkpoints), `inside`:
                           the one check of a path read from a file, reading only regular files
    store/frame_io.py      reading frame files safely, checking the row a frame carries
    store/errors.py        StoreError and its kinds
    store/lock.py          WriterLock: one writer at a time
    store/checkpoint.py    Checkpoint: the count of committed records, outside the database
    store/reader.py        StoreReader, Record, read_frame: reading, by anyone, read-only
    store/writer.py        Store: opening for writing, append
    store/async_writer.py  AsyncWriter: appends off the pick loop's thread
    store/sweep.py         what a writer may touch: the directory check and the orphan sweep
    store/verify.py        verify: every record complete, nothing committed lost
    store/recover.py       recover: rows rebuilt from the frame files

It depends on the standard library and numpy only, and imports nothing else of ours.
"""

from store.async_writer import AsyncWriter
from store.checkpoint import Checkpoint
from store.errors import DiskFull, FrameMismatch, FrameMissing, StoreError, StoreLocked, is_disk_full
from store.files import atomic_write_bytes, atomic_write_json, fsync_dir, inside, open_regular, sha256_bytes, sha256_file
from store.layout import CHECKPOINT_NAME, DB_NAME, FRAME_META, FRAMES, LOCK_NAME, QUARANTINE, RECOVERING_NAME
from store.lock import WriterLock
from store.reader import Record, StoreReader, connect_readonly, read_frame
from store.record import COLUMNS, FORMAT_VERSION, JSON_COLUMNS, Poke, PokeExtra
from store.recover import recover
from store.splits import split_for_episode
from store.verify import unreferenced_files, verify
from store.writer import Store

__all__ = [
    "AsyncWriter", "CHECKPOINT_NAME", "COLUMNS", "Checkpoint", "DB_NAME", "DiskFull", "FORMAT_VERSION",
    "FRAMES", "FRAME_META", "FrameMismatch", "FrameMissing", "JSON_COLUMNS", "LOCK_NAME", "Poke", "PokeExtra", "QUARANTINE", "RECOVERING_NAME",
    "Record", "Store", "StoreError", "StoreLocked", "StoreReader", "WriterLock", "atomic_write_bytes",
    "atomic_write_json", "connect_readonly", "fsync_dir", "inside", "is_disk_full", "open_regular", "read_frame", "recover",
    "sha256_bytes", "sha256_file", "split_for_episode", "unreferenced_files", "verify",
]
