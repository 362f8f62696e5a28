"""The retraining process and the daemon's counts after kills: no trainer outlives its daemon, a stale one
is reaped, a failed retrain keeps its batch, and status tells written records from queued ones."""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

from cell.config import load_config
from cell.control import request
from cell.daemon import Daemon
from cell.retrain import RetrainScheduler
from conftest import META, ROOT, daemon_status, frame, instant_dict, start_daemon, wait_for, write_config
from model.parent_watch import identity
from store import Store

# The real trainer's entry point (model.train.main) with its training replaced by a long wait.
SLOW_TRAINER = textwrap.dedent("""
    import os, sys, time, pathlib
    import model.train as mt
    def train(*args, **kwargs):
        pathlib.Path(sys.argv[1]).write_text(str(os.getpid()))
        time.sleep(120)
        return {"status": "ok", "exit_code": 0}
    mt.train = train
    sys.exit(mt.main(["--data", sys.argv[2], "--quiet"]))
""")

# A trainer still in its imports (torch takes seconds on a loaded cell), before any code of its own runs: the
# pid file says it got there, the sleep stands for the rest of the imports.
IMPORTING_TRAINER = textwrap.dedent("""
    import os, sys, time, pathlib
    pathlib.Path(sys.argv[1]).write_text(str(os.getpid()))
    time.sleep(120)
    import model.train
""")


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(")")[1].split()[0] != "Z"


def test_trainer_ends_when_its_daemon_is_killed(tmp_path):
    (tmp_path / "trainer.py").write_text(SLOW_TRAINER)
    pidfile = tmp_path / "trainer.pid"
    d = instant_dict(tmp_path / "data")
    d["retrain"].update(enabled=True, every=5,
                        command=["{python}", str(tmp_path / "trainer.py"), str(pidfile), "{data}"])
    p = start_daemon(write_config(tmp_path, d), tmp_path / "data")
    try:
        wait_for(lambda: pidfile.exists() and pidfile.read_text(), timeout=60, what="trainer started")
        trainer = int(pidfile.read_text())
        assert pid_alive(trainer)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    wait_for(lambda: not pid_alive(trainer), timeout=10, what="the orphaned trainer to exit")


def test_trainer_killed_with_its_daemon_while_still_importing(tmp_path):
    """The daemon SIGKILLed while its trainer cannot watch it yet (bench/soak_kill.py's stale trainers): the
    kernel ends the trainer (PR_SET_PDEATHSIG, set by the bootstrap the daemon starts it through)."""
    (tmp_path / "trainer.py").write_text(IMPORTING_TRAINER)
    pidfile = tmp_path / "trainer.pid"
    d = instant_dict(tmp_path / "data")
    d["retrain"].update(enabled=True, every=5,
                        command=["{python}", str(tmp_path / "trainer.py"), str(pidfile), "{data}"])
    p = start_daemon(write_config(tmp_path, d), tmp_path / "data")
    trainer = None
    try:
        wait_for(lambda: pidfile.exists() and pidfile.read_text(), timeout=60, what="trainer importing")
        trainer = int(pidfile.read_text())
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        wait_for(lambda: not pid_alive(trainer), timeout=10, what="the trainer killed mid-import to exit")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if trainer is not None and pid_alive(trainer):
            os.kill(trainer, signal.SIGKILL)


def test_bootstrap_starts_nothing_for_a_daemon_already_gone(tmp_path):
    """The daemon died before the bootstrap's prctl took: the trainer is not started at all."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    ident = identity(gone.pid)
    gone.wait()
    marker = tmp_path / "started"
    r = subprocess.run([sys.executable, "-m", "model.parent_watch", sys.executable, "-c",
                        f"open({str(marker)!r}, 'w')"], env={**os.environ, "DBP_PARENT": ident}, cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 128 + signal.SIGTERM and not marker.exists()
    r = subprocess.run([sys.executable, "-m", "model.parent_watch", str(tmp_path / "no-such-trainer")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 127 and len(r.stderr.strip().splitlines()) == 1 and "no-such-trainer" in r.stderr


def test_a_stale_trainer_is_reaped_at_start(tmp_path):
    """One that does not watch its parent (an older trainer, say) is stopped by the next daemon."""
    data = tmp_path / "data"
    cfg = load_config(write_config(tmp_path, instant_dict(data)))
    stale = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], start_new_session=True)
    try:
        with Store.open(data, cell_id="c") as s:
            s.set_meta("retrain_proc", {"ident": identity(stale.pid)})
        events = []
        with Store.open(data, cell_id="c") as s:
            RetrainScheduler(cfg, data, s, lambda e, **k: events.append((e, k)))
            assert s.get_meta_json("retrain_proc") is None
        assert stale.wait(15) == -signal.SIGTERM
        assert events == [("retrain_reap", {"pid": stale.pid})]
    finally:
        if stale.poll() is None:
            stale.kill()


def test_a_recycled_pid_is_not_taken_for_the_trainer(tmp_path):
    """The stale entry names a pid now used by another process (same pid, other start time): left alone."""
    data = tmp_path / "data"
    cfg = load_config(write_config(tmp_path, instant_dict(data)))
    bystander = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True)
    try:
        with Store.open(data, cell_id="c") as s:
            s.set_meta("retrain_proc", {"ident": f"{bystander.pid}:1"})
            RetrainScheduler(cfg, data, s, lambda *a, **k: None)
        time.sleep(0.3)
        assert bystander.poll() is None
    finally:
        bystander.kill()
        bystander.wait()


def test_a_failed_retrain_keeps_its_batch(tmp_path):
    data = tmp_path / "data"
    d = instant_dict(data)
    d["retrain"].update(enabled=True, every=1, command=["{python}", "-c", "raise SystemExit(3)"])
    cfg = load_config(write_config(tmp_path, d))
    rgb, depth = frame()
    with Store.open(data, cell_id="c") as s:
        for _ in range(3):
            s.append(dict(META, episode=0), rgb, depth)
        r = RetrainScheduler(cfg, data, s, lambda *a, **k: None)
        r.poll()
        assert r.running
        r.proc.wait(20)
        r.poll()
        assert r.last["status"] == "failed (3)" and r.last["last_id"] == 0 and r.last["failures"] == 1
        assert not r.running and r.retry_at > time.time()  # waits before it tries the same batch again
        r.retry_at = 0.0
        r.poll()
        assert r.running
        r.proc.wait(20)
        r.poll()
        assert r.last["last_id"] == 0 and r.last["failures"] == 2
        assert s.get_meta_json("retrain")["last_id"] == 0


def test_status_tells_written_records_from_queued_ones(tmp_path, monkeypatch):
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    d = Daemon(cfg, status_stream=open(os.devnull, "w"))
    gate = threading.Event()
    real = Store.append

    def slow_append(self, *a, **k):
        gate.wait(30)
        return real(self, *a, **k)

    monkeypatch.setattr(Store, "append", slow_append)
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        s = wait_for(lambda: (lambda s: s if s["picks"] >= 3 else None)(daemon_status(d.data_dir)), what="picks")
        assert s["records"] == 0 and s["queued"] >= 3  # nothing is on disk yet
        out = subprocess.run([sys.executable, "-m", "cell.cli", "status", "--data", str(d.data_dir)],
                             capture_output=True, text=True, cwd=ROOT)
        assert "records in store: 0 (+" in out.stdout and "queued for the writer" in out.stdout
        gate.set()  # the writer catches up (the loop may have blocked on a full queue meanwhile)
        wait_for(lambda: daemon_status(d.data_dir)["records"] >= s["picks"], what="written")
    finally:
        gate.set()
        request(d.data_dir, "stop")
        t.join(20)
    with Store.open(d.data_dir, readonly=True) as st:
        assert len(st) == d.session_picks
