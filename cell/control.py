"""The daemon's control socket: a Unix socket in the data directory, owner-only (mode 0600, and the peer's
uid is checked with SO_PEERCRED, since file modes do not stop root). One JSON request per connection,
one JSON reply.

No client can jam it: one thread serves every connection at once through a selector (non-blocking I/O),
each connection gets `REQUEST_DEADLINE` seconds to send one line of at most `MAX_REQUEST` bytes, and at most
`MAX_CONNECTIONS` are open together (a new one closes the oldest). A request that is not a JSON object, not
UTF-8, too large, too slow, or that makes the handler raise gets `{"ok": false, "error": "bad request: ..."}`
and the server goes on serving, so `cell stop` always gets through.

A client that gives up on a command must be able to say it was not carried out: `request` sends a `deadline`
(Unix time; client and daemon share the host's clock) a margin before it stops waiting, and the server never
hands the handler a request it reads past that deadline (a frozen daemon, thawed, drops what it missed).
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

SOCKET_NAME = "control.sock"
MAX_REQUEST = 4096       # bytes, newline included: a request is one short JSON object
MAX_REPLY = 1 << 20      # the most `request()` reads from a daemon (a status reply is a few KB)
REQUEST_DEADLINE = 1.0   # seconds from connect to a complete request line; then as long again to take the reply
MAX_CONNECTIONS = 64     # open at once; one more closes the oldest
ACCEPT_BATCH = 16        # accepts per turn, fewer than MAX_CONNECTIONS: a flood never evicts a connection
                         # before its first read

# AF_UNIX paths (sun_path) hold 108 bytes on Linux, the terminating NUL included. The socket is bound under the
# temporary name `.control.sock.PID` first, longer than `control.sock` by up to 9 bytes (PIDs have at most 7
# digits: pid_max is at most 2**22), so that name bounds how long the data directory's path may be.
MAX_SOCKET_PATH = 107
PID_DIGITS = 7
MAX_DATA_DIR = MAX_SOCKET_PATH - len(f"/.{SOCKET_NAME}.") - PID_DIGITS
REPLY_MARGIN = 1.0       # seconds a client keeps waiting for the reply after its request's deadline

_DENIED = b'{"ok": false, "error": "permission denied: not the cell owner"}\n'
_JSON_KINDS = {list: "an array", str: "a string", int: "a number", float: "a number", bool: "a boolean",
               type(None): "null"}


class ControlError(RuntimeError):
    """No daemon answers at the socket, or it refused the request."""


def socket_path(data_dir: Path) -> Path:
    return Path(data_dir) / SOCKET_NAME


def _temporary_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}")


def data_dir_problem(data_dir: Path | str, field: str = "cell.data_dir") -> str | None:
    """Why `data_dir` cannot hold the control socket (its path too long for AF_UNIX), named by `field`; or None."""
    n = len(os.fsencode(str(data_dir)))
    if n <= MAX_DATA_DIR:
        return None
    return (f"{field}: {data_dir} is {n} bytes long, too long for the cell's control socket in it: a Unix socket's "
            f"path holds at most {MAX_SOCKET_PATH} bytes, so the data directory's may have at most {MAX_DATA_DIR}; "
            f"give a shorter path")


def _socket_or_nothing(path: Path) -> bool:
    """Whether a socket of this user's is at `path` (False: nothing is). ControlError, touching nothing, for
    anything else there: only a socket a daemon made may be removed, never a file somebody put there."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return False
    if stat.S_ISSOCK(st.st_mode) and st.st_uid == os.getuid():
        return True
    kind = ("a socket of another user" if stat.S_ISSOCK(st.st_mode) else "a symbolic link" if stat.S_ISLNK(st.st_mode)
            else "a directory" if stat.S_ISDIR(st.st_mode) else "a regular file" if stat.S_ISREG(st.st_mode)
            else "a special file")
    raise ControlError(f"{path} is {kind}, not a control socket this cell made: left untouched; move it out of "
                       f"{path.parent}, then start the cell again")


def _stale_socket(path: Path) -> bool:
    """Whether `path` is a socket a killed daemon left (nobody listens), which may be removed."""
    if not _socket_or_nothing(path):
        return False
    if _alive(path):
        raise ControlError(f"another daemon is already running on {path.parent}")
    return True


def check_control_path(data_dir: Path) -> None:
    """ControlError, touching nothing, when the daemon could not make its socket in `data_dir`: a path too long
    for AF_UNIX, or something other than a socket where it goes."""
    problem = data_dir_problem(data_dir, "the data directory")
    if problem:
        raise ControlError(problem)
    _socket_or_nothing(socket_path(data_dir))


def late_by(req: dict[str, Any], now: float | None = None) -> float | None:
    """Seconds past the request's `deadline` (a number, Unix time), or None when it has none or it is not past."""
    deadline = req.get("deadline")
    if isinstance(deadline, bool) or not isinstance(deadline, int | float):
        return None
    late = (time.time() if now is None else now) - deadline
    return late if late > 0 else None


def _peer_uid(conn: socket.socket) -> int:
    creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", creds)[1]


def _bad(why: str) -> bytes:
    return (json.dumps({"ok": False, "error": f"bad request: {why}"}) + "\n").encode()


class _Conn:
    __slots__ = ("sock", "buf", "out", "deadline", "closed")

    def __init__(self, sock: socket.socket, deadline: float):
        self.sock, self.buf, self.out, self.deadline, self.closed = sock, b"", b"", deadline, False


class ControlServer:
    """Serves requests on one thread. `handler(request) -> reply` is called on that thread, one request at a
    time, with a dict; it must be quick (it holds up every other client). Whatever it raises becomes an
    error reply. A request read past its `deadline` is answered by the server itself and reported to
    `on_withdrawn(request, seconds_late)`, never handed to the handler."""

    def __init__(self, data_dir: Path, handler: Callable[[dict[str, Any]], dict[str, Any]], *,
                 max_request: int = MAX_REQUEST, deadline: float = REQUEST_DEADLINE,
                 max_connections: int = MAX_CONNECTIONS,
                 on_withdrawn: Callable[[dict[str, Any], float], None] | None = None):
        self.path = socket_path(data_dir)
        self.handler, self.on_withdrawn = handler, on_withdrawn
        self.max_request, self.deadline, self.max_connections = max_request, deadline, max_connections
        problem = data_dir_problem(data_dir, "the data directory")
        if problem:
            raise ControlError(problem)
        if _stale_socket(self.path):
            self.path.unlink()  # left by a daemon that was killed
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        # Bound under a temporary name and renamed into place once listening, so a client never finds a
        # socket that refuses it (between bind and listen, connect gets ECONNREFUSED).
        tmp = _temporary_path(self.path)
        if _stale_socket(tmp):
            tmp.unlink()  # this PID's, from an earlier boot
        old = os.umask(0o177)  # created 0600: never a moment when others could connect
        try:
            self.sock.bind(str(tmp))
        finally:
            os.umask(old)
        os.chmod(tmp, 0o600)
        self.sock.listen(128)
        os.replace(tmp, self.path)
        self.sock.setblocking(False)
        self._uid = os.getuid()
        self._conns: dict[int, _Conn] = {}  # by fd, oldest first
        self._sel: selectors.BaseSelector | None = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, name="control", daemon=True)

    def start(self) -> ControlServer:
        self.thread.start()
        return self

    # --------------------------------------------------------------------------------- the loop
    def _serve(self) -> None:
        self._sel = sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ, None)
        try:
            while not self._stop.is_set():
                try:
                    self._turn(sel)
                except Exception:  # the loop itself must never die; one bad turn costs a moment
                    time.sleep(0.05)
        finally:
            for c in list(self._conns.values()):
                self._drop(c)
            sel.close()

    def _turn(self, sel: selectors.BaseSelector) -> None:
        timeout = 0.2
        if self._conns:
            soonest = min(c.deadline for c in self._conns.values())
            timeout = min(timeout, max(0.0, soonest - time.monotonic()))
        listener_ready = False
        for key, mask in sel.select(timeout):
            c = key.data
            if c is None:
                listener_ready = True
                continue
            if c.closed:
                continue
            try:  # connections first, then new ones: a flood of connects cannot starve a waiting request
                if mask & selectors.EVENT_READ and not c.out:
                    self._read(c)
                elif mask & selectors.EVENT_WRITE:
                    self._flush(c)
            except Exception:
                self._drop(c)
        if listener_ready:
            self._accept()
        now = time.monotonic()
        for c in [c for c in self._conns.values() if c.deadline <= now]:
            if c.out:
                self._drop(c)  # it does not take its reply
            else:
                self._give_up(c, _bad(f"no complete request within {self.deadline:g} s"))

    def _accept(self) -> None:
        for _ in range(ACCEPT_BATCH):
            try:
                sock, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # out of file descriptors, say: the next turn tries again
                time.sleep(0.01)
                return
            try:
                sock.setblocking(False)
                if _peer_uid(sock) != self._uid:
                    with contextlib.suppress(OSError):
                        sock.send(_DENIED)
                    sock.close()
                    continue
            except OSError:
                sock.close()
                continue
            while len(self._conns) >= self.max_connections:
                self._give_up(next(iter(self._conns.values())),
                              _bad(f"more than {self.max_connections} connections at once; this was the oldest"))
            c = _Conn(sock, time.monotonic() + self.deadline)
            self._conns[sock.fileno()] = c
            assert self._sel is not None
            self._sel.register(sock, selectors.EVENT_READ, c)

    def _read(self, c: _Conn) -> None:
        try:
            chunk = c.sock.recv(self.max_request - len(c.buf))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        c.buf += chunk
        end = c.buf.find(b"\n")
        if end >= 0:
            self._answer(c, self._reply_for(c.buf[:end]))
        elif not chunk:  # the client shut its side: what it sent is the request
            self._answer(c, self._reply_for(c.buf))
        elif len(c.buf) >= self.max_request:  # read no more of it than the limit
            self._answer(c, _bad(f"request too large (over {self.max_request} bytes)"))

    def _reply_for(self, line: bytes) -> bytes:
        try:
            text = line.decode("utf-8")
        except UnicodeDecodeError:
            return _bad("the request is not UTF-8 text")
        if not text.strip():
            return _bad('empty request; send one JSON object such as {"cmd": "status"}')
        try:
            req = json.loads(text)
        except RecursionError:
            return _bad("the request is nested too deeply")
        except ValueError as exc:
            return _bad(f"not JSON: {exc}")
        if not isinstance(req, dict):
            kind = _JSON_KINDS.get(type(req), type(req).__name__)
            return _bad(f'expected a JSON object such as {{"cmd": "status"}}, got {kind}')
        late = late_by(req)
        if late is not None:  # its client has given up on it, saying it was not carried out
            if self.on_withdrawn is not None:
                with contextlib.suppress(Exception):
                    self.on_withdrawn(req, late)
            return (json.dumps({"ok": False, "error": f"withdrawn: read {late:.1f} s after its deadline"}) +
                    "\n").encode()
        try:
            reply = self.handler(req)
            if not isinstance(reply, dict):
                raise TypeError(f"the handler returned {type(reply).__name__}, not a dict")
            return (json.dumps(reply) + "\n").encode()
        except Exception as exc:  # a bug in a handler is an answer, not a dead control thread
            return _bad(f"the cell failed on {req.get('cmd')!r}: {type(exc).__name__}: {exc}")

    def _answer(self, c: _Conn, reply: bytes) -> None:
        c.out, c.buf = reply, b""
        c.deadline = time.monotonic() + self.deadline
        assert self._sel is not None
        self._sel.modify(c.sock, selectors.EVENT_WRITE, c)
        self._flush(c)

    def _flush(self, c: _Conn) -> None:
        try:
            sent = c.sock.send(c.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # the client hung up before the reply
            self._drop(c)
            return
        c.out = c.out[sent:]
        if not c.out:
            self._drop(c)

    def _give_up(self, c: _Conn, reply: bytes) -> None:
        """Close a connection now, telling it why if its buffer has room (it never blocks the loop)."""
        with contextlib.suppress(OSError):
            c.sock.send(reply)
        self._drop(c)

    def _drop(self, c: _Conn) -> None:
        if c.closed:
            return
        c.closed = True
        self._conns.pop(c.sock.fileno(), None)
        with contextlib.suppress(KeyError, ValueError, OSError):
            if self._sel is not None:
                self._sel.unregister(c.sock)
        c.sock.close()

    def close(self) -> None:
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(timeout=2)
        self.sock.close()
        self.path.unlink(missing_ok=True)


def _alive(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _read_reply(s: socket.socket, deadline: float, limit: int) -> bytes:
    """One line, read within the deadline and at most `limit` bytes of it; b"" when closed before any."""
    buf = b""
    while b"\n" not in buf:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError
        s.settimeout(left)
        chunk = s.recv(min(65536, limit + 1 - len(buf)))
        if not chunk:
            break
        buf += chunk
        if len(buf) > limit and b"\n" not in buf:
            raise ControlError(f"the reply is too large (over {limit} bytes)")
    return buf.split(b"\n", 1)[0]


def _connect(path: Path, data_dir: Path, timeout: float, deadline: float) -> socket.socket:
    while True:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(max(deadline - time.monotonic(), 0.001))
        try:
            s.connect(str(path))
            return s
        except BlockingIOError:  # the listen backlog is full (someone floods it): try again until the deadline
            s.close()
            if time.monotonic() >= deadline:
                raise ControlError(f"the cell on {data_dir} is flooded with connections: it did not accept "
                                   f"this one within {timeout:g} s") from None
            time.sleep(0.01)
        except FileNotFoundError:
            s.close()
            raise ControlError(f"no cell is running on {data_dir} (no {path.name})") from None
        except PermissionError:
            s.close()
            raise ControlError(f"permission denied on {path}: only the cell's owner may control it") from None
        except TimeoutError:
            s.close()
            raise ControlError(f"the cell on {data_dir} did not answer within {timeout:g} s (nothing was sent)") from None
        except OSError as exc:
            s.close()
            raise ControlError(f"cannot reach the cell on {path}: {exc.strerror or exc}") from None


def request(data_dir: Path, cmd: str, timeout: float = 5.0, **args: Any) -> dict[str, Any]:
    """Send one command to the daemon on `data_dir` and return its reply; ControlError, with a line meant
    for a person, when no daemon answers within `timeout` seconds or it refuses."""
    path = socket_path(data_dir)
    deadline = time.monotonic() + timeout
    # The daemon must read the request by then; the margin after it is the reply's time to come back.
    withdraw_at = time.time() + max(timeout - REPLY_MARGIN, timeout / 2)
    late = (f"the cell on {data_dir} did not answer within {timeout:g} s: {cmd!r} was not carried out "
            f"(a cell that reads it later drops it)")
    s = _connect(path, data_dir, timeout, deadline)
    with s:
        try:
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):  # refused mid-send (too large,
                s.sendall((json.dumps({"cmd": cmd, **args, "deadline": withdraw_at}) + "\n").encode())  # say)
            raw = _read_reply(s, deadline, MAX_REPLY)
        except TimeoutError:
            raise ControlError(late) from None
        except ControlError as exc:
            raise ControlError(f"the cell on {data_dir} sent a bad reply: {exc}") from None
        except OSError as exc:
            raise ControlError(f"lost the connection to the cell on {path}: {exc.strerror or exc}") from None
    if not raw:
        raise ControlError(f"the cell on {data_dir} closed the connection without a reply")
    try:
        reply = json.loads(raw)
    except (ValueError, RecursionError):
        raise ControlError(f"the cell on {data_dir} sent a reply that is not JSON") from None
    if not isinstance(reply, dict):
        raise ControlError(f"the cell on {data_dir} sent a reply that is not a JSON object")
    if not reply.get("ok", False):
        raise ControlError(str(reply.get("error", "request refused")))
    return reply
