"""A process pool whose workers end with the process that started them.

`cell benchmark` and the closed-loop bench run simulations and trainings in spawned worker processes. A
SIGTERM or SIGKILL to the parent alone (a `kill PID`, a scheduler's timeout) runs none of its clean-up, and
the workers would go on for the rest of their jobs, holding the cores and writing into the run's directory.
Each worker here watches its parent and exits once it is gone (re-parented: `os.getppid()` changes). Not
PR_SET_PDEATHSIG, as sim_drivers.ur_emulator.testing gives the emulator: a spawned worker can only set it from
its initializer, too late if the parent is already gone, and it fires when the creating *thread* ends.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor

PARENT_POLL_S = 0.5
ORPHAN_EXIT = 143  # as a SIGTERM would end it


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(ORPHAN_EXIT)  # no clean-up to run: the parent that wanted the results is gone


def _start(parent: int, initializer, initargs) -> None:
    threading.Thread(target=_watch_parent, args=(parent,), name="watch-parent", daemon=True).start()
    if initializer is not None:
        initializer(*initargs)


def worker_pool(workers: int, initializer=None, initargs: tuple = ()) -> ProcessPoolExecutor:
    """`workers` spawned processes (fresh interpreters: no forked torch or MuJoCo state), each running
    `initializer(*initargs)` first (initargs may hold a multiprocessing queue: they are passed at start-up)."""
    import multiprocessing
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start,
                               initargs=(os.getpid(), initializer, initargs))
