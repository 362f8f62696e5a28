"""A trainer started by the cell daemon ends when the daemon dies, whatever killed it, at any instant.

The daemon names itself in `DBP_PARENT` as "PID:START" (START: the process's start time in clock ticks
since boot, from /proc, so a recycled pid is not mistaken for the daemon) and starts the trainer through
`python -m model.parent_watch CMD...` (`exec_watched`): a stdlib-only bootstrap that sets Linux's
PR_SET_PDEATHSIG and then execs CMD, which keeps the setting. So the kernel signals the trainer the moment
the daemon goes, even while it still imports torch (seconds on a loaded cell, before any code of its own
runs). The trainer's `watch_parent` adds a watcher thread that checks the daemon is still alive: it covers
wrappers in between (a shell in a `retrain.command`) and other systems. Either way the trainer gets SIGTERM,
as from `cell stop`, and its checkpoint lets the next retrain resume.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading

ENV = "DBP_PARENT"
PR_SET_PDEATHSIG = 1


def process_start_time(pid: int) -> int | None:
    """The process's start time (clock ticks since boot), or None when no such process runs."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode(errors="replace")
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            return 0  # someone else's process, but alive
        return 0  # alive; no /proc to tell a recycled pid apart
    fields = stat[stat.rindex(")") + 2:].split()  # the command name may hold spaces and brackets
    return None if fields[0] == "Z" else int(fields[19])


def identity(pid: int | None = None) -> str:
    pid = os.getpid() if pid is None else pid
    return f"{pid}:{process_start_time(pid)}"


def alive(ident: str) -> bool:
    pid, _, start = ident.partition(":")
    now = process_start_time(int(pid))
    return now is not None and (now == 0 or str(now) == start)


def _signal_on_parent_death() -> None:
    """PR_SET_PDEATHSIG: SIGTERM from the kernel when our parent (its creating thread) ends; kept across exec."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: the watcher alone
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def watch(ident: str, poll_s: float = 1.0, pdeathsig: bool = True) -> None:
    """SIGTERM this process once the process `ident` (`identity()`) is gone: a watcher thread, and with
    `pdeathsig`, when that process is our direct parent, PR_SET_PDEATHSIG as well (it fires when the parent's
    creating *thread* ends, so a pool spawned from a passing thread leaves it off)."""
    pid = ident.partition(":")[0]
    if pdeathsig and pid.isdigit() and os.getppid() == int(pid):
        _signal_on_parent_death()

    def watcher() -> None:
        while alive(ident):
            threading.Event().wait(poll_s)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watcher, name="parent-watch", daemon=True).start()


def watch_parent(poll_s: float = 1.0) -> bool:
    """Arm both guards when started by a daemon (`DBP_PARENT` set); returns whether it did."""
    ident = os.environ.get(ENV, "")
    if not ident.partition(":")[0].isdigit():
        return False
    watch(ident, poll_s)
    return True


def exec_watched(argv: list[str]) -> None:
    """Become `argv` with PR_SET_PDEATHSIG set, when `DBP_PARENT` names our parent (the daemon that started us).
    A daemon gone before the prctl took (we were reparented) gets no trainer at all."""
    ident = os.environ.get(ENV, "")
    pid = ident.partition(":")[0]
    if pid.isdigit():
        if os.getppid() == int(pid):
            _signal_on_parent_death()
        if os.getppid() != int(pid) or not alive(ident):  # checked after the prctl: no instant is uncovered
            sys.exit(128 + signal.SIGTERM)  # as if the signal had come
    try:
        os.execvp(argv[0], argv)
    except OSError as exc:
        print(f"model.parent_watch: cannot start {argv[0]}: {exc.strerror}", file=sys.stderr)
        sys.exit(127)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        print("usage: python -m model.parent_watch COMMAND [ARG ...]", file=sys.stderr)
        sys.exit(2)
    exec_watched(sys.argv[1:])
