"""The store under attack: a second writer, a missing or damaged database, a lost WAL, stray files, a
read-only medium, a full disk. Each case loses nothing and says what is wrong in one line."""

import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import META, cli, daemon_status, daemon_with_a_disk_that_fills, frame, instant_dict, mount_tmpfs, start_daemon, wait_for, write_config
from store import DB_NAME, QUARANTINE, AsyncWriter, Store, StoreError, StoreLocked, WriterLock, recover


def make_store(path: Path, n: int = 5, episode: int = 0) -> list[str]:
    rgb, depth = frame()
    with Store.open(path, cell_id="c") as s:
        return [s.append(dict(META, episode=episode), rgb, depth) for _ in range(n)]


def tree(path: Path) -> dict[str, bytes]:
    """Every file under path with its bytes: what 'touching nothing' is checked against."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def frames_of(path: Path) -> list[Path]:
    return sorted((path / "frames").rglob("*.npz"))


# ----------------------------------------------------------------------------- 1. one writer at a time
def test_a_second_writer_is_refused_without_touching_anything(tmp_path):
    make_store(tmp_path, 3)
    first = Store.open(tmp_path, cell_id="c")
    # What the first writer has in flight: a temporary and a renamed frame not yet committed.
    inflight = tmp_path / "frames" / "00000" / ("a" * 32 + ".npz.tmp")
    renamed = tmp_path / "frames" / "00000" / ("b" * 32 + ".npz")
    inflight.write_bytes(b"half a frame")
    renamed.write_bytes(b"a whole frame")
    before = tree(tmp_path)
    with pytest.raises(StoreLocked, match=rf"pid {os.getpid()}"):
        Store.open(tmp_path, cell_id="c")
    assert tree(tmp_path) == before
    assert WriterLock.holder(tmp_path) == os.getpid()
    first.close()
    assert WriterLock.holder(tmp_path) is None


def test_a_second_daemon_on_a_running_store_leaves_the_first_picking(tmp_path):
    data = tmp_path / "data"
    cfg = write_config(tmp_path, instant_dict(data))
    p = start_daemon(cfg, data)
    try:
        wait_for(lambda: daemon_status(data)["picks"] >= 3, what="first daemon picking")
        pid = daemon_status(data)["pid"]
        for _ in range(3):
            out = cli("run", "--config", cfg, "--data", data, "--max-picks", "3")
            assert out.returncode == 1, out.stderr
            lines = out.stderr.strip().splitlines()
            assert len(lines) == 1 and f"pid {pid}" in lines[0] and "Traceback" not in out.stderr
        n = daemon_status(data)["picks"]
        wait_for(lambda: daemon_status(data)["picks"] >= n + 3, what="first daemon still picking")
        assert p.poll() is None
    finally:
        p.terminate()
        assert p.wait(20) == 0, p.stderr.read().decode()
    assert cli("data", "verify", data).returncode == 0


# ------------------------------------------------------------------- 2. no database, damaged, foreign
@pytest.mark.parametrize("damage", ["emptied", "deleted", "garbage_header"])
def test_a_store_without_a_readable_database_is_never_written(tmp_path, damage):
    make_store(tmp_path, 6)
    db = tmp_path / DB_NAME
    if damage == "emptied":
        db.write_bytes(b"")
    elif damage == "deleted":
        db.unlink()
    else:
        db.write_bytes(b"this is not SQLite" * 300)
    before = tree(tmp_path)
    with pytest.raises(StoreError, match="recover|damaged"):
        Store.open(tmp_path, cell_id="c")
    assert tree(tmp_path) == before
    assert len(frames_of(tmp_path)) == 6


def test_cell_run_on_an_emptied_database_keeps_every_frame(tmp_path):
    data = tmp_path / "data"
    make_store(data, 6)
    (data / DB_NAME).write_bytes(b"")
    out = cli("run", "--config", write_config(tmp_path, instant_dict(data)), "--data", data, "--max-picks", "3")
    assert out.returncode == 1 and "recover" in out.stderr and "Traceback" not in out.stderr
    assert len(frames_of(data)) == 6


def test_a_foreign_directory_is_refused_untouched(tmp_path):
    home = tmp_path / "home"
    (home / "frames").mkdir(parents=True)
    (home / "frames" / "holiday.jpg").write_bytes(b"jpeg")
    (home / "notes.txt").write_text("mine")
    os.chmod(home, 0o755)
    before = tree(home)
    out = cli("run", "--config", write_config(tmp_path, instant_dict(home)), "--data", home, "--max-picks", "3")
    assert out.returncode == 1 and str(home) in out.stderr and "Traceback" not in out.stderr
    assert tree(home) == before and (home.stat().st_mode & 0o777) == 0o755
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("x")
    with pytest.raises(StoreError, match="not a dataset store"):
        Store.open(other, cell_id="c")
    assert sorted(p.name for p in other.iterdir()) == ["thesis.tex"]


def test_the_sweep_quarantines_all_but_its_own_temporaries(tmp_path):
    make_store(tmp_path, 2)
    ep = tmp_path / "frames" / "00000"
    own_tmp = ep / ("c" * 32 + ".npz.tmp")
    own_tmp.write_bytes(b"partial")
    uncommitted = ep / ("d" * 32 + ".npz")
    uncommitted.write_bytes(b"renamed, never committed")
    foreign = ep / "README"
    foreign.write_text("someone's notes")
    with Store.open(tmp_path, cell_id="c") as s:
        assert s.swept == {"deleted_tmp": 1, "quarantined": 2}
        assert s.verify() == []
    assert not own_tmp.exists() and not uncommitted.exists() and not foreign.exists()
    q = tmp_path / QUARANTINE / "frames" / "00000"
    assert (q / uncommitted.name).read_bytes() == b"renamed, never committed"
    assert (q / "README").read_text() == "someone's notes"


def test_verify_reports_frame_files_no_record_references(tmp_path):
    make_store(tmp_path, 2)
    stray = tmp_path / "frames" / "00000" / ("e" * 32 + ".npz")
    stray.write_bytes(b"x")
    with Store.open(tmp_path, readonly=True) as s:
        assert s.unreferenced_files() == [str(stray.relative_to(tmp_path))]
    out = cli("data", "verify", tmp_path)
    assert out.returncode == 0 and "no record references" in out.stdout and stray.name in out.stdout


# -------------------------------------------------------------- 3. committed records lost with the WAL
def killed_writer_copy(src: Path, dst: Path, n: int) -> None:
    """dst: src as a kill -9 leaves it after n records committed only to the WAL (never checkpointed)."""
    rgb, depth = frame()
    s = Store.open(src, cell_id="c")
    s._conn.execute("PRAGMA wal_autocheckpoint=0")
    for _ in range(n):
        s.append(dict(META, episode=1), rgb, depth)
    shutil.copytree(src, dst)  # while the writer is open: the WAL holds every row
    s.close()
    (dst / "store.lock").unlink()


def test_records_lost_with_a_damaged_wal_are_recovered_exactly(tmp_path):
    make_store(tmp_path / "src", 3)
    killed_writer_copy(tmp_path / "src", tmp_path / "d", 5)
    d = tmp_path / "d"
    with open(d / f"{DB_NAME}-wal", "r+b") as f:
        f.write(b"garbage!" * 4)  # SQLite now discards the whole WAL without a word
    with Store.open(d, readonly=True) as s:
        assert len(s) == 3
        problems = s.verify()
    assert any("5 committed records are missing" in p for p in problems), problems
    out = cli("data", "verify", d)
    assert out.returncode == 1 and "5 committed records are missing" in out.stdout
    with pytest.raises(StoreError, match="5 committed records are missing"):
        Store.open(d, cell_id="c")  # a daemon refuses to write on top of it
    assert len(frames_of(d)) == 8
    out = cli("data", "recover", d)
    assert out.returncode == 0 and "5 records rebuilt" in out.stdout, out.stdout + out.stderr
    with Store.open(d, readonly=True) as s, Store.open(tmp_path / "src", readonly=True) as src:
        assert s.verify() == [] and len(s) == 8
        got = {r.uid: (r.id, r.y, r.z, r.frame_sha256) for r in s.records()}
        want = {r.uid: (r.id, r.y, r.z, r.frame_sha256) for r in src.records()}
    assert got == want  # ids, labels and hashes exactly as first committed


def test_recover_rebuilds_a_damaged_database_setting_the_old_one_aside(tmp_path):
    uids = make_store(tmp_path, 4)
    (tmp_path / DB_NAME).write_bytes(b"\x00garbage" * 512)
    counts = recover(tmp_path)
    assert counts["recovered"] == 4 and counts["damaged_database"]
    assert Path(counts["damaged_database"]).read_bytes() == b"\x00garbage" * 512  # set aside, not deleted
    with Store.open(tmp_path, readonly=True) as s:
        assert sorted(r.uid for r in s.records()) == sorted(uids) and s.verify() == []
    with Store.open(tmp_path, cell_id="c") as s:  # writable again, ids carry on
        rgb, depth = frame()
        s.append(dict(META, episode=0), rgb, depth)
        assert s.last_id() == 5


def test_recover_refuses_while_a_daemon_writes(tmp_path):
    make_store(tmp_path, 1)
    with Store.open(tmp_path, cell_id="c"):
        with pytest.raises(StoreLocked):
            recover(tmp_path)


# ---------------------------------------------------------------------- 12. damaged pages, odd files
def test_verify_on_a_frame_path_that_is_a_directory(tmp_path):
    make_store(tmp_path, 2)
    f = frames_of(tmp_path)[0]
    f.unlink()
    f.mkdir()
    out = cli("data", "verify", tmp_path)
    assert out.returncode == 1 and "cannot be read" in out.stdout and "Traceback" not in out.stderr


def test_a_damaged_page_is_reported_not_a_traceback(tmp_path):
    rgb, depth = frame()
    with Store.open(tmp_path, cell_id="c") as s:
        for _i in range(300):
            s.append(dict(META, episode=0, extra={"pad": "x" * 200}), rgb, depth)
    db = tmp_path / DB_NAME
    assert not (tmp_path / f"{DB_NAME}-wal").exists() or (tmp_path / f"{DB_NAME}-wal").stat().st_size == 0
    data = bytearray(db.read_bytes())
    page = 4096
    for p in range(2, len(data) // page - 1):
        data[p * page + 8: p * page + 400] = b"\xa5" * 392  # cell content of most pages
    db.write_bytes(bytes(data))
    out = cli("data", "verify", tmp_path)
    assert out.returncode in (1, 2) and "Traceback" not in out.stderr
    assert "damaged" in (out.stdout + out.stderr) or "malformed" in (out.stdout + out.stderr)
    out = cli("data", "info", tmp_path)
    assert out.returncode != 0 and "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    with pytest.raises(StoreError):
        Store.open(tmp_path, cell_id="c")


# -------------------------------------------------------------------- read-only medium and full disk
@pytest.fixture
def tmpfs(tmp_path):
    yield from mount_tmpfs(tmp_path, "3m")


def test_readers_open_a_store_on_a_read_only_medium(tmpfs):
    uids = make_store(tmpfs / "s", 3)
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    with Store.open(tmpfs / "s", readonly=True) as s:
        assert [r.uid for r in s.records()] == uids and s.verify() == []
    out = cli("data", "info", tmpfs / "s")
    assert out.returncode == 0 and "3 records" in out.stdout, out.stderr
    out = cli("data", "verify", tmpfs / "s")
    assert out.returncode == 0


def test_writer_keeps_records_through_a_full_disk(tmpfs):
    """A real full disk: the writer holds the record that hit it, says so, and writes it once there is room."""
    store = Store.open(tmpfs / "s", cell_id="c")
    writer = AsyncWriter(store, retry_s=0.05)
    filler = tmpfs / "filler"
    with open(filler, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1, (48, 64)).astype(np.float32)
    uids = [writer.submit(dict(META, episode=0), rgb, depth) for _ in range(4)]
    deadline = time.time() + 10
    while writer.disk_full is None and time.time() < deadline:
        time.sleep(0.02)
    assert writer.disk_full is not None and "disk full" in writer.disk_full
    assert not list((tmpfs / "s" / "frames").rglob("*.tmp"))  # its own partial temporary, removed
    filler.unlink()
    writer.flush()
    assert writer.disk_full is None
    assert sorted(r.uid for r in store.records()) == sorted(uids) and store.verify() == []
    writer.close()
    store.close()


def test_a_full_disk_pauses_the_daemon_until_the_writer_gets_through(tmp_path, monkeypatch):
    """The daemon's side of a full disk (injected, so it runs everywhere): pause with "disk full", keep
    every record, resume when the writer gets through."""
    d, full = daemon_with_a_disk_that_fills(tmp_path, monkeypatch)
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        wait_for(lambda: daemon_status(d.data_dir)["picks"] >= 3, what="picks")
        full.set()
        s = wait_for(lambda: (lambda s: s if s["state"] == "paused" else None)(daemon_status(d.data_dir)), what="pause")
        assert s["reason"].startswith("disk full")
        picks = s["picks"]
        time.sleep(0.3)
        assert daemon_status(d.data_dir)["picks"] == picks  # nothing moves while it cannot store
        full.clear()
        wait_for(lambda: daemon_status(d.data_dir)["state"] == "running", what="resumed by itself")
        wait_for(lambda: daemon_status(d.data_dir)["picks"] >= picks + 3, what="picking again")
    finally:
        from cell.control import request
        request(d.data_dir, "stop")
        t.join(20)
    with Store.open(d.data_dir, readonly=True) as s:
        assert len(s) == d.session_picks and s.verify() == []


def test_a_store_killed_before_its_first_record_opens_again(tmp_path):
    Store.open(tmp_path, cell_id="c").close()
    (tmp_path / DB_NAME).write_bytes(b"")  # killed while SQLite was creating it
    for side in ("-wal", "-shm"):
        (tmp_path / f"{DB_NAME}{side}").unlink(missing_ok=True)
    with Store.open(tmp_path, cell_id="c") as s:
        rgb, depth = frame()
        s.append(dict(META, episode=0), rgb, depth)
        assert len(s) == 1 and s.verify() == []


def test_opening_on_a_full_disk_is_one_clear_error(tmpfs):
    make_store(tmpfs / "s", 1)
    (tmpfs / "s" / "store.checkpoint").unlink()  # so opening must write a new one
    with open(tmpfs / "filler", "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
    with pytest.raises(StoreError, match="disk is full|disk full"):
        Store.open(tmpfs / "s", cell_id="c")
    (tmpfs / "filler").unlink()
    with Store.open(tmpfs / "s", cell_id="c") as s:
        assert len(s) == 1 and s.verify() == []
