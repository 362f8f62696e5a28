"""A client for the emulator's admin port: JSON requests, one per line, answered by one JSON line (and
a binary blob after it when the answer says `bytes`). Used by tests, fault injection and the camera."""

from __future__ import annotations

import json
import socket


class AdminError(RuntimeError):
    """The emulator answered a request with an error, or is not there."""


class AdminClient:
    def __init__(self, host: str = "127.0.0.1", port: int = 30200, timeout: float = 10.0):
        self.host, self.port, self.timeout = host, port, timeout
        self._sock: socket.socket | None = None
        self._buf = b""

    def _connect(self) -> socket.socket:
        if self._sock is None:
            try:
                self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
            except OSError as exc:
                raise AdminError(f"no UR emulator admin port at {self.host}:{self.port} ({exc})") from None
            self._buf = b""
        return self._sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _read(self, n: int | None) -> bytes:
        """A line (n None) or exactly n bytes."""
        while (b"\n" not in self._buf) if n is None else (len(self._buf) < n):
            chunk = self._sock.recv(1 << 20)
            if not chunk:
                raise AdminError("the UR emulator closed its admin connection")
            self._buf += chunk
        if n is None:
            out, self._buf = self._buf.split(b"\n", 1)
        else:
            out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def request(self, cmd: str, **kw) -> tuple[dict, bytes | None]:
        sock = self._connect()
        try:
            sock.sendall((json.dumps({"cmd": cmd, **kw}) + "\n").encode())
            reply = json.loads(self._read(None))
            blob = self._read(int(reply["bytes"])) if "bytes" in reply else None
        except (OSError, ValueError) as exc:
            self.close()
            raise AdminError(f"admin request {cmd!r} failed: {exc}") from None
        if not reply.get("ok"):
            raise AdminError(f"admin request {cmd!r}: {reply.get('error')}")
        return reply, blob

    def __call__(self, cmd: str, **kw) -> dict:
        return self.request(cmd, **kw)[0]
