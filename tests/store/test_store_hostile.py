"""The store against a hostile or unlucky user (issue 22): a recover killed half-way, paths in a record or
a frame's metadata that leave the store, a foreign directory with a `frames/` folder, FIFOs, symlinks and
huge files where frames should be, a read-only medium. Each loses nothing, hides nothing, and says what is
wrong in one line."""

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

import test_store_damage
from conftest import ROOT, instant_dict, write_config
from store import DB_NAME, QUARANTINE, FrameMissing, Store, StoreError, inside, recover
from test_store_damage import cli, frames_of, make_store, tree

tmpfs = test_store_damage.tmpfs  # a fixture: a small filesystem of our own, remountable read-only

# `cell data recover` killed with SIGKILL right after its k-th rebuilt row: a deterministic instant of the
# real recover (the kill is real; only when it comes is chosen).
RECOVER_KILLED_AFTER = """
import os, signal, sys
from store import recover, writer
insert, n = writer.Store._insert, [0]
def insert_then_die(self, row):
    insert(self, row)
    n[0] += 1
    if n[0] == int(sys.argv[2]):
        os.kill(os.getpid(), signal.SIGKILL)
writer.Store._insert = insert_then_die
recover(sys.argv[1])
"""

# Runs a command under a 1 GiB address-space limit and prints its exit code and peak memory (kB) first.
MEASURED = """
import resource, subprocess, sys
resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))
out = subprocess.run(sys.argv[1:], capture_output=True, text=True, timeout=120)
print(out.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
sys.stdout.write(out.stdout)
sys.stderr.write(out.stderr)
"""


def snapshot(data: Path) -> dict[str, tuple]:
    with Store.open(data, readonly=True) as s:
        return {r.uid: (r.id, r.y, r.z, r.frame_sha256) for r in s.records()}


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def plant(path: Path, template: Path, **changes) -> dict:
    """A frame file at `path` made from a real one, its metadata changed (a new uid unless given)."""
    with np.load(template) as npz:
        arrays = {k: npz[k] for k in npz.files}
    row = dict(json.loads(str(arrays.pop("meta"))), uid=uuid.uuid4().hex, id=999)
    row.update(changes)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays, meta=np.array(json.dumps(row)))
    return row


# ------------------------------------------------------------------- 1. a recover killed half-way
@pytest.mark.parametrize("k", [1, 5, 12])
def test_a_recover_killed_half_way_is_finished_by_a_restart_before_any_run(tmp_path, k):
    data = tmp_path / "data"
    make_store(data, 12)
    want = snapshot(data)
    (data / DB_NAME).unlink()
    out = subprocess.run([sys.executable, "-c", RECOVER_KILLED_AFTER, str(data), str(k)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == -signal.SIGKILL, out.stderr
    # The checkpoint still counts 12, and the database has k: verify says so and says what to do.
    out = cli("data", "verify", data)
    assert out.returncode == 1 and f"cell data recover {data}" in out.stdout, out.stdout
    before = tree(data)
    cfg = write_config(tmp_path, instant_dict(data))
    out = cli("run", "--config", cfg, "--data", data, "--max-picks", "3")
    assert out.returncode == 1 and "cell data recover" in one_line(out.stderr)
    assert tree(data) == before and not (data / QUARANTINE).exists()  # no frame hidden in quarantine/
    out = cli("data", "recover", data)  # restarted: finishes the job
    assert out.returncode == 0 and f"{12 - k} records rebuilt" in out.stdout, out.stdout + out.stderr
    assert snapshot(data) == want  # ids, labels and hashes as first committed
    assert cli("data", "verify", data).returncode == 0
    out = cli("run", "--config", cfg, "--data", data, "--max-picks", "3")
    assert out.returncode == 0, out.stderr
    assert len(snapshot(data)) == 15 and cli("data", "verify", data).returncode == 0
    assert not (data / QUARANTINE).exists() or not list((data / QUARANTINE).rglob("*.npz"))


def test_a_database_behind_its_frames_is_never_written(tmp_path):
    """A database (and its checkpoint) restored from an older copy: its newer frames are committed records
    it lacks, not orphans to move to quarantine/."""
    data = tmp_path / "data"
    make_store(data, 3)
    shutil.copy(data / DB_NAME, tmp_path / "old.sqlite")
    shutil.copy(data / "store.checkpoint", tmp_path / "old.checkpoint")
    make_store(data, 4)
    want = snapshot(data)
    for suffix in ("-wal", "-shm"):  # what the reader left of the newer database
        (data / f"{DB_NAME}{suffix}").unlink(missing_ok=True)
    shutil.copy(tmp_path / "old.sqlite", data / DB_NAME)
    shutil.copy(tmp_path / "old.checkpoint", data / "store.checkpoint")
    before = tree(data)
    with pytest.raises(StoreError, match="behind its frames.*cell data recover"):
        Store.open(data, cell_id="c")
    assert tree(data) == before
    out = cli("data", "verify", data)
    assert out.returncode == 1 and "4 frame files" in out.stdout and "records the database lacks" in out.stdout
    assert recover(data)["recovered"] == 4 and snapshot(data) == want


def test_recover_says_what_the_old_checkpoint_counted_that_no_frame_holds(tmp_path):
    make_store(tmp_path, 4)
    frames_of(tmp_path)[0].unlink()
    (tmp_path / DB_NAME).unlink()
    out = cli("data", "recover", tmp_path)
    assert out.returncode == 0 and "3 records rebuilt" in out.stdout, out.stdout + out.stderr
    assert "1 record(s) the old checkpoint counted have no frame file left" in out.stdout
    assert cli("data", "verify", tmp_path).returncode == 0


# ------------------------------------------------------------ 8. paths from metadata and from rows
@pytest.mark.parametrize("escape", ["../escaped/pwn.npz", "frames/00000/../../../escaped/pwn.npz", "absolute"])
def test_recover_never_moves_a_frame_outside_the_store(tmp_path, escape):
    data = tmp_path / "data"
    make_store(data, 2)
    target = str(tmp_path / "anywhere" / "pwn.npz") if escape == "absolute" else escape
    planted = data / QUARANTINE / "frames" / "00000" / "x.npz"
    plant(planted, frames_of(data)[0], frame_file=target)
    in_frames = data / "frames" / "00001" / "y.npz"
    plant(in_frames, frames_of(data)[0], frame_file=target, episode=1)
    out = cli("data", "recover", data)
    assert out.returncode == 0 and "0 records rebuilt" in out.stdout, out.stdout + out.stderr
    assert out.stdout.count("outside the store") == 2 and "left where it is" in out.stdout
    assert planted.is_file() and in_frames.is_file()  # reported, left where they are
    assert not (tmp_path / "escaped").exists() and not (tmp_path / "anywhere").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]
    assert len(snapshot(data)) == 2


@pytest.mark.parametrize("escape", ["../outside.npz", "frames/../../outside.npz", "absolute", "frames/../store.lock"])
def test_a_row_naming_a_file_outside_the_store_is_never_read(tmp_path, escape):
    data = tmp_path / "data"
    make_store(data, 2)
    victim = frames_of(data)[0]
    shutil.copy(victim, tmp_path / "outside.npz")  # the same bytes: a hash check alone would pass it
    rel = str(tmp_path / "outside.npz") if escape == "absolute" else escape
    with sqlite3.connect(data / DB_NAME) as conn:
        conn.execute("UPDATE records SET frame_file = ? WHERE uid = ?", (rel, victim.stem))
    out = cli("data", "verify", data)
    assert out.returncode == 1 and "outside the store's frames/ folder" in out.stdout, out.stdout
    with Store.open(data, readonly=True) as s:
        rec = next(r for r in s.records() if r.uid == victim.stem)
        for check_hash in (True, False):
            with pytest.raises(FrameMissing, match="outside"):
                rec.arrays(check_hash=check_hash)


def test_inside_is_the_one_path_check(tmp_path):
    (tmp_path / "frames").mkdir()
    os.symlink("/etc", tmp_path / "frames" / "out")
    os.symlink(tmp_path / "frames", tmp_path / "back")
    assert inside(tmp_path, "frames/a.npz") == tmp_path / "frames" / "a.npz"
    assert inside(tmp_path, "back/a.npz") == tmp_path / "back" / "a.npz"  # a symlink that stays inside
    for rel in ("../x", "/etc/passwd", "frames/out/passwd", "frames/../..", ".", "", "a\0b", 5, None, ["a"]):
        assert inside(tmp_path, rel) is None, rel


# ----------------------------------------------------------------------- 10. a foreign directory
@pytest.mark.parametrize("case", ["no_record_anywhere", "a_planted_record_beside_foreign_files"])
def test_recover_refuses_a_directory_that_merely_has_a_frames_folder(tmp_path, case):
    home = tmp_path / "home"
    (home / "frames" / "trip").mkdir(parents=True)
    (home / "frames" / "trip" / "holiday.jpg").write_bytes(b"jpeg")
    np.savez(home / "frames" / "trip" / "arrays.npz", a=np.zeros(3))  # somebody's archive, not a frame
    if case == "a_planted_record_beside_foreign_files":
        src = tmp_path / "src"
        make_store(src, 1)
        shutil.copytree(src / "frames", home / "frames", dirs_exist_ok=True)
        (home / "notes.txt").write_text("mine")
    before = tree(home)
    out = cli("data", "recover", home)
    line = one_line(out.stderr)
    assert out.returncode == 1 and str(home) in line and "not" in line and "nothing was written" in line
    assert tree(home) == before
    assert not any((home / n).exists() for n in (DB_NAME, "store.lock", "store.checkpoint", "store.recovering"))


# ------------------------------------------------------------------ 13. FIFOs, symlinks, huge files
def test_recover_skips_what_is_not_a_regular_file_under_frames(tmp_path):
    data = tmp_path / "data"
    make_store(data, 3)
    (data / DB_NAME).unlink()
    ep = data / "frames" / "00000"
    os.mkfifo(ep / "fifo.npz")  # open() of a FIFO waits for a writer forever
    outside = tmp_path / "elsewhere.npz"
    row = plant(outside, frames_of(data)[0])
    os.symlink(outside, ep / f"{row['uid']}.npz")  # a valid record, but the file lives outside the store
    os.symlink("/dev/zero", ep / "zero.npz")
    out = cli("data", "recover", data, timeout=60)
    assert out.returncode == 0 and "3 records rebuilt" in out.stdout, out.stdout + out.stderr
    assert "fifo.npz: a FIFO, not a regular file" in out.stdout
    assert f"{row['uid']}.npz: a symbolic link, not a regular file" in out.stdout
    assert "zero.npz: a symbolic link" in out.stdout
    assert len(snapshot(data)) == 3 and (ep / "fifo.npz").exists() and outside.is_file()


@pytest.mark.parametrize("hostile", ["fifo", "symlink_to_a_huge_file", "symlink_to_dev_zero", "huge_file"])
def test_verify_reads_only_regular_frame_files_of_a_frames_size(tmp_path, hostile):
    data = tmp_path / "data"
    make_store(data, 2)
    victim = frames_of(data)[0]
    victim.unlink()
    huge = tmp_path / "huge.bin"
    if hostile == "fifo":
        os.mkfifo(victim)
    elif hostile == "symlink_to_dev_zero":
        os.symlink("/dev/zero", victim)
    else:
        with open(huge if hostile == "symlink_to_a_huge_file" else victim, "wb") as f:
            f.truncate(1536 << 20 if hostile == "symlink_to_a_huge_file" else 300 << 20)  # sparse: no disk used
        if hostile == "symlink_to_a_huge_file":
            os.symlink(huge, victim)
    out = subprocess.run([sys.executable, "-c", MEASURED, sys.executable, "-m", "cell.cli", "data", "verify",
                          str(data)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    rc, peak_kb = map(int, out.stdout.splitlines()[0].split())
    assert rc == 1 and "Traceback" not in out.stderr, out.stdout + out.stderr
    why = {"fifo": "cannot be read (a FIFO, not a regular file)", "huge_file": "cannot be read (314572800 bytes, "
           "more than a frame file can be", "symlink_to_a_huge_file": "is outside the store's frames/ folder (or a "
           "symlink out of it)", "symlink_to_dev_zero": "is outside the store's frames/ folder (or a symlink out of it)"}
    assert f"frame file {victim.relative_to(data)} {why[hostile]}" in out.stdout, out.stdout
    assert peak_kb < 400_000  # the interpreter and its imports; never the file


# --------------------------------------------------------------------- 15. a read-only medium
@pytest.mark.parametrize("database", ["deleted", "intact"])
def test_recover_on_a_read_only_filesystem_is_one_line(tmpfs, database):
    make_store(tmpfs / "s", 3)
    if database == "deleted":
        (tmpfs / "s" / DB_NAME).unlink()
    before = tree(tmpfs / "s")
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    out = cli("data", "recover", tmpfs / "s")
    line = one_line(out.stderr)
    assert out.returncode == 1 and "Read-only file system" in line and "nothing was lost" in line, line
    assert tree(tmpfs / "s") == before
