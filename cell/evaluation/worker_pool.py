"""A process pool whose workers end with the process that started them.

`cell benchmark` and the closed-loop bench run simulations and trainings in spawned worker processes. A
SIGTERM or SIGKILL to the parent alone (a `kill PID`, a scheduler's timeout) runs none of its clean-up, and
the workers would go on for the rest of their jobs, holding the cores and writing into the run's directory.
Each worker here watches its parent as the daemon's trainer does (model.parent_watch) and is SIGTERMed once it
is gone.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

PARENT_POLL_S = 0.5


def _start(parent: str, initializer, initargs) -> None:
    from model.parent_watch import watch
    watch(parent, PARENT_POLL_S, pdeathsig=False)  # the pool may be spawned from any thread: the watcher alone
    if initializer is not None:
        initializer(*initargs)


def worker_pool(workers: int, initializer=None, initargs: tuple = ()) -> ProcessPoolExecutor:
    """`workers` spawned processes (fresh interpreters: no forked torch or MuJoCo state), each running
    `initializer(*initargs)` first (initargs may hold a multiprocessing queue: they are passed at start-up)."""
    import multiprocessing

    from model.parent_watch import identity
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start,
                               initargs=(identity(), initializer, initargs))
