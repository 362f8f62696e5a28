"""ur_rtde's RTDEControlInterface in a child process of its own, so that the library cannot kill the host.

When the network comes back after a drop, ur_rtde 1.6.5's control interface reconnects from inside its own
receive thread (`receiveCallback` -> `reconnect()`): it replaces the thread object and the robot state under the
thread that is running, that thread loops on beside the new one, and within seconds the process dies of SIGSEGV
(or std::terminate). No use of the old object from outside prevents it (scripts/ur_rtde_return.py reproduces it
with ur_rtde alone). So the interface lives in a child, and the connection kills the child as soon as it counts
the network as dropped (`URConnection.resync`), before the network can return; a new child serves the new
interface. The receive, IO and dashboard interfaces stay in the host: they do not reconnect by themselves.

`ControlProcess` stands in for the interface: each method is a call into the child over a Unix socket, one per
calling thread, so a command blocked in the child (a stopJ on a dead network) never holds up a getter on another
thread; the child runs each connection on its own thread (ur_rtde releases the GIL while it waits). `initPeriod`
and `waitPeriod` time the cycle here, as ur_rtde does, without a round trip.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from multiprocessing.connection import Client, Connection, Listener

START_TIMEOUT_S = 60.0  # s for the child to start and construct the interface (the script upload included)
DISCONNECT_TIMEOUT_S = 1.5  # s for ur_rtde's own disconnect (it sleeps 0.5 s) before the child is killed anyway
_BUILTIN_ERRORS = {e.__name__: e for e in (RuntimeError, ValueError, TypeError, IndexError, OverflowError)}


class AsyncStatus:
    """`getAsyncOperationProgressEx()`'s answer, carried back from the child."""

    def __init__(self, operation_id: int, running: bool, progress: int):
        self._id, self._running, self._progress = operation_id, running, progress

    def operationId(self) -> int:  # noqa: N802 (ur_rtde's name)
        return self._id

    def isAsyncOperationRunning(self) -> bool:  # noqa: N802
        return self._running

    def progress(self) -> int:
        return self._progress


class ControlProcess:
    """An RTDEControlInterface(host, frequency, flags) in a child process; `kill()` ends it at once."""

    def __init__(self, host: str, frequency: float, flags: int):
        self.frequency = float(frequency)
        self._dir = tempfile.mkdtemp(prefix="ur-control-")  # the socket, and what the caller keeps there (folder)
        self.folder = self._dir
        self._address = os.path.join(self._dir, "s")
        self._key = os.urandom(16)
        self._local = threading.local()
        self._conns: weakref.WeakSet[Connection] = weakref.WeakSet()  # a thread's goes with the thread
        self._lock = threading.Lock()
        self._dead = False
        # By its path, isolated (-I: not its folder, nor PYTHONPATH, on sys.path): the standard library and ur_rtde only.
        self.proc = subprocess.Popen([sys.executable, "-I", os.path.abspath(__file__), self._address, host,
                                      repr(float(frequency)), str(int(flags))], stdin=subprocess.PIPE)
        try:
            # The socket's key, not on the command line. The pipe stays open: the child ends when it closes, which
            # it does when this process ends, however it ends.
            self.proc.stdin.write(self._key.hex().encode() + b"\n")
            self.proc.stdin.flush()
            self._call("__ready__", (), START_TIMEOUT_S)  # the constructor's outcome
        except BaseException:
            self.kill()
            raise

    # -------------------------------------------------------------------------------- calls
    def _gone(self, why: str) -> Exception:
        from drivers.base import Disconnected  # here: the child, run by its path, has no `drivers`
        return Disconnected(f"{why} (the controller connection was dropped, or ur_rtde crashed in it)")

    def _conn(self, timeout: float) -> Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            deadline = time.monotonic() + timeout
            while True:
                if self._dead or self.proc.poll() is not None:
                    raise self._gone(f"ur_rtde's control process has ended ({self.proc.returncode})")
                try:
                    conn = Client(self._address, family="AF_UNIX", authkey=self._key)
                    break
                except (FileNotFoundError, ConnectionRefusedError):
                    if time.monotonic() > deadline:
                        raise RuntimeError("ur_rtde's control process did not start") from None
                    time.sleep(0.01)
            self._local.conn = conn
            with self._lock:
                self._conns.add(conn)
        return conn

    def _call(self, name: str, args: tuple, timeout: float | None = None):
        """`name(*args)` in the child; `timeout` bounds the wait for the answer (the driver's worker bounds the rest)."""
        try:
            conn = self._conn(START_TIMEOUT_S)
            conn.send((name, args))
            if timeout is not None and not conn.poll(timeout):
                raise RuntimeError(f"ur_rtde's control process: {name} did not answer in {timeout:g} s")
            ok, value = conn.recv()
        except (EOFError, OSError) as exc:  # the child died (killed after a drop, or crashed)
            raise self._gone(f"{name}: ur_rtde's control process is gone ({type(exc).__name__})") from None
        if not ok:
            kind, text = value
            raise _BUILTIN_ERRORS.get(kind, RuntimeError)(text)
        if isinstance(value, tuple) and value and value[0] == "__async__":
            return AsyncStatus(*value[1:])
        return value

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        return lambda *args: self._call(name, args)

    def isConnected(self) -> bool:  # noqa: N802
        """False once the child has ended (killed after a drop, or crashed), as ur_rtde's says of a dead socket."""
        from drivers.base import Disconnected
        try:
            return bool(self._call("isConnected", ()))
        except Disconnected:
            return False

    def initPeriod(self) -> float:  # noqa: N802
        return time.monotonic()

    def waitPeriod(self, start: float) -> None:  # noqa: N802
        rest = start + 1.0 / self.frequency - time.monotonic()
        if rest > 0:
            time.sleep(rest)

    def disconnect(self) -> None:
        """Disconnect in the child, then end it (it would still reconnect by itself after a drop)."""
        try:
            if not self._dead and self.proc.poll() is None:
                self._call("disconnect", (), DISCONNECT_TIMEOUT_S)
        finally:
            self.kill()

    def kill(self) -> None:
        """End the child now (SIGKILL: no destructor of ur_rtde's runs); every call from here on fails."""
        self._dead = True
        with contextlib.suppress(ProcessLookupError):
            self.proc.send_signal(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(5.0)
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        with self._lock:
            conns, self._conns = list(self._conns), weakref.WeakSet()
        for conn in conns:  # wakes any thread still waiting on an answer
            with contextlib.suppress(OSError):
                conn.close()
        _remove_folder(self._dir)


def _remove_folder(folder: str) -> None:
    """The child's folder (made by ControlProcess, holding only its socket and files the host put there)."""
    with contextlib.suppress(OSError):
        for name in os.listdir(folder):
            os.unlink(os.path.join(folder, name))
        os.rmdir(folder)


# ----------------------------------------------------------------------------------- the child
def _exit_with_parent(address: str) -> None:
    """The host's end of stdin closes when it ends, however it ends (PR_SET_PDEATHSIG would follow the thread that
    started the child, not the process); the socket's folder, with the control script the host wrote there, goes
    with the child (a host that ended cannot)."""
    sys.stdin.buffer.read()
    _remove_folder(os.path.dirname(address))
    os._exit(0)  # no interpreter teardown under ur_rtde's threads


def _serve(ctl, conn: Connection) -> None:
    with contextlib.suppress(EOFError, OSError):
        while True:
            name, args = conn.recv()
            try:
                value = None if name == "__ready__" else getattr(ctl, name)(*args)
                if name == "getAsyncOperationProgressEx":
                    value = ("__async__", int(value.operationId()), bool(value.isAsyncOperationRunning()),
                             int(value.progress()))
                conn.send((True, value))
            except Exception as exc:
                conn.send((False, (type(exc).__name__, str(exc))))


def _child(address: str, host: str, frequency: str, flags: str) -> None:
    key = bytes.fromhex(sys.stdin.buffer.readline().decode().strip())
    threading.Thread(target=_exit_with_parent, args=(address,), daemon=True).start()
    listener = Listener(address, family="AF_UNIX", authkey=key)
    first = listener.accept()  # the constructor's caller, whose "__ready__" waits for the outcome
    import rtde_control
    try:
        ctl = rtde_control.RTDEControlInterface(host, float(frequency), int(flags))
    except Exception as exc:  # said to the caller, then the child ends
        first.recv()
        first.send((False, (type(exc).__name__, str(exc))))
        return
    threading.Thread(target=_serve, args=(ctl, first), daemon=True).start()
    while True:
        conn = listener.accept()
        threading.Thread(target=_serve, args=(ctl, conn), daemon=True).start()


if __name__ == "__main__":
    _child(*sys.argv[1:5])
    os._exit(0)  # no interpreter teardown under ur_rtde's threads
