"""Who may use the operator's page, and how a command is told from a forged one.

- Loopback by default; another address only with a token (`cell web --token-file`, checked at start-up).
- With a token every request but the login is authenticated: by the session cookie a login sets (HttpOnly,
  SameSite=Strict) or by `Authorization: Bearer TOKEN`. The token is compared in constant time.
- A command changes the cell, so it is a POST that needs a session (a cookie, never the bearer header alone),
  that session's CSRF token in the `X-CSRF-Token` header, and an Origin (or Referer) naming this server.
- Bound to loopback, the Host header must name loopback too: a page elsewhere that rebinds its DNS name to
  127.0.0.1 cannot read the cell through the browser.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

COOKIE = "cell_session"
CSRF_HEADER = "x-csrf-token"
SESSION_TTL_S = 12 * 3600  # a shift and then some: the tablet logs in again the next day
MAX_SESSIONS = 64  # one more evicts the oldest


class TokenError(ValueError):
    """The token file cannot serve: the message names the file and what is wrong."""


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 and localhost; a name that is none of these is not taken on trust."""
    if host.strip("[]").lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def read_token(path: str | Path) -> str:
    """The token in a file (its first line, stripped); TokenError when missing, unreadable or too short."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TokenError(f"--token-file {p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TokenError(f"--token-file {p}: cannot read it ({exc})") from None
    token = text.strip().splitlines()[0].strip() if text.strip() else ""
    if len(token) < 16:
        raise TokenError(f"--token-file {p}: the token must be at least 16 characters (it has {len(token)}); "
                         "make one with: python3 -c 'import secrets; print(secrets.token_urlsafe(32))'")
    return token


def token_matches(given: str | None, token: str) -> bool:
    """Constant time in the token's content (hmac.compare_digest), for any given string."""
    return given is not None and hmac.compare_digest(given.encode("utf-8", "replace"), token.encode("utf-8"))


@dataclass
class Session:
    csrf: str
    created: float


class Sessions:
    """Session id -> its CSRF token, in memory: a restarted `cell web` logs everyone out, which is safe."""

    def __init__(self, ttl: float = SESSION_TTL_S, limit: int = MAX_SESSIONS):
        self.ttl, self.limit = ttl, limit
        self._by_id: OrderedDict[str, Session] = OrderedDict()
        self._lock = threading.Lock()

    def new(self) -> tuple[str, Session]:
        sid, s = secrets.token_urlsafe(32), Session(secrets.token_urlsafe(32), time.time())
        with self._lock:
            self._by_id[sid] = s
            while len(self._by_id) > self.limit:
                self._by_id.popitem(last=False)
        return sid, s

    def get(self, sid: str | None) -> Session | None:
        if not sid:
            return None
        with self._lock:
            s = self._by_id.get(sid)
            if s is not None and time.time() - s.created > self.ttl:
                del self._by_id[sid]
                s = None
        return s


def bearer(authorization: str | None) -> str | None:
    if authorization and authorization[:7].lower() == "bearer ":
        return authorization[7:].strip()
    return None


def host_allowed(host_header: str | None, bound_host: str) -> bool:
    """Bound to loopback: only loopback names in Host. Bound elsewhere (a token is required there): any."""
    if not is_loopback(bound_host):
        return True
    if not host_header:
        return False
    name = urlsplit(f"//{host_header}").hostname or ""
    return is_loopback(name)


def same_origin(origin: str | None, referer: str | None, host_header: str | None) -> bool:
    """The request comes from a page this server served: Origin (or, without it, Referer) names the Host."""
    source = origin if origin and origin != "null" else referer
    if not source or not host_header:
        return False
    parts = urlsplit(source)
    return parts.scheme in ("http", "https") and parts.netloc.lower() == host_header.lower()
