"""The daemon's control socket: a Unix socket in the data directory, owner-only (mode 0600, and the peer's
uid is checked with SO_PEERCRED, since file modes do not stop root). One JSON request per connection,
one JSON reply."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import struct
import threading
from pathlib import Path
from typing import Any, Callable

SOCKET_NAME = "control.sock"


class ControlError(RuntimeError):
    """No daemon answers at the socket, or it refused the request."""


def socket_path(data_dir: Path) -> Path:
    return Path(data_dir) / SOCKET_NAME


def _peer_uid(conn: socket.socket) -> int:
    creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", creds)[1]


class ControlServer:
    """Serves requests on a thread; `handler(request) -> reply` runs on that thread and must be quick."""

    def __init__(self, data_dir: Path, handler: Callable[[dict[str, Any]], dict[str, Any]]):
        self.path = socket_path(data_dir)
        self.handler = handler
        if self.path.exists():
            if _alive(self.path):
                raise ControlError(f"another daemon is already running on {self.path.parent}")
            self.path.unlink()  # left by a daemon that was killed
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)  # created 0600: never a moment when others could connect
        try:
            self.sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        self.sock.listen(8)
        self.sock.settimeout(0.2)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, name="control", daemon=True)

    def start(self) -> "ControlServer":
        self.thread.start()
        return self

    def _serve(self) -> None:
        uid = os.getuid()
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (socket.timeout, OSError):
                continue
            with conn:
                try:
                    conn.settimeout(2.0)
                    if _peer_uid(conn) != uid:
                        conn.sendall(b'{"ok": false, "error": "permission denied: not the cell owner"}\n')
                        continue
                    request = json.loads(_read_line(conn))
                    reply = self.handler(request)
                except (ValueError, OSError) as exc:
                    reply = {"ok": False, "error": f"bad request: {exc}"}
                with contextlib.suppress(OSError):  # the client hung up before the reply
                    conn.sendall((json.dumps(reply) + "\n").encode())

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2) if self.thread.is_alive() else None
        self.sock.close()
        self.path.unlink(missing_ok=True)


def _read_line(conn: socket.socket) -> bytes:
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = conn.recv(65536)
        if not chunk:
            break
        buf += chunk
    return buf


def _alive(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def request(data_dir: Path, cmd: str, timeout: float = 5.0, **args: Any) -> dict[str, Any]:
    path = socket_path(data_dir)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        s.connect(str(path))
    except FileNotFoundError:
        raise ControlError(f"no cell is running on {data_dir} (no {path.name})") from None
    except PermissionError:
        raise ControlError(f"permission denied on {path}: only the cell's owner may control it") from None
    except OSError as exc:
        raise ControlError(f"cannot reach the cell on {path}: {exc.strerror or exc}") from None
    with s:
        s.sendall((json.dumps({"cmd": cmd, **args}) + "\n").encode())
        raw = _read_line(s)
    if not raw:
        raise ControlError(f"the cell on {data_dir} closed the connection without a reply")
    reply = json.loads(raw)
    if not reply.get("ok", False):
        raise ControlError(reply.get("error", "request refused"))
    return reply
