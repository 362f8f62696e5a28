"""The benchmarks' worker pool: results come back as from any pool, and a parent killed outright (SIGKILL,
which runs none of its clean-up) takes its workers with it instead of leaving them running their jobs."""

import os
import signal
import subprocess
import sys
from pathlib import Path

from cell.evaluation.worker_pool import worker_pool
from conftest import ROOT, wait_until

PARENT = """
import time
from cell.evaluation.worker_pool import worker_pool
pool = worker_pool(2)
jobs = [pool.submit(time.sleep, 120) for _ in range(2)]
print("submitted", flush=True)
time.sleep(120)
"""


def _workers_of(pid: int) -> list[int]:
    """The live spawned pool workers whose parent is `pid` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        state, ppid = stat.rsplit(")", 1)[1].split()[:2]
        if int(ppid) == pid and state != "Z" and b"spawn_main" in cmdline:
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_the_pool_runs_jobs_after_its_initializer(tmp_path):
    with worker_pool(2, os.chdir, (str(tmp_path),)) as pool:
        assert pool.submit(os.getcwd).result(timeout=60) == str(tmp_path)
        assert sorted(pool.map(pow, [2, 3], [10, 2])) == [9, 1024]


def test_workers_exit_when_their_parent_is_killed_outright():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
    workers = []
    try:
        assert parent.stdout.readline().strip() == "submitted"
        workers = wait_until(lambda: w if len(w := _workers_of(parent.pid)) == 2 else None, 60, "two workers")
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        wait_until(lambda: not any(_alive(w) for w in workers), 15, "the orphaned workers to exit")
    finally:
        if parent.poll() is None:
            parent.kill()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
