"""The operator's page as a FastAPI app: `create_app(WebSettings)` (cell/cli/commands/web_cmd.py serves it).

    GET  /                     the page (static/index.html, with this session's CSRF token)
    GET  /login, POST /login   the token login (only where a token is set); sets the session cookie
    GET  /static/...           the page's script and style (served here: the page needs no internet)
    GET  /api/state            the snapshot (cell/tools/web/snapshot.py) as JSON
    GET  /api/events           the same, pushed as server-sent events every `push_every` s
    GET  /api/frame.png?id=N   record N's frame with the bins and the last pokes drawn in
    POST /api/command/NAME     pause, resume, stop, reset-bins, confirm-reset: the daemon's reply, or its
                               refusal verbatim (409)

The daemon is reached only through its control socket and the store only read: nothing here can slow or
stop the pick loop. Who may do what: cell/tools/web/security.py.
"""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from cell.control import ControlError, request
from cell.tools.web import security
from cell.tools.web.frame import FrameCache
from cell.tools.web.snapshot import Snapshots

STATIC = Path(__file__).with_name("static")
COMMANDS = ("pause", "resume", "stop", "reset-bins", "confirm-reset")  # what the page's buttons send
MAX_LOGIN_BODY = 4096
# Every page and reply: scripts only from here, and no framing (a page elsewhere cannot overlay the buttons).
HARDENING = {"content-security-policy": "default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
                                        "frame-ancestors 'none'; form-action 'self'; base-uri 'none'",
             "x-frame-options": "DENY", "x-content-type-options": "nosniff", "referrer-policy": "same-origin"}


@dataclass
class WebSettings:
    data_dir: Path
    host: str = "127.0.0.1"
    token: str | None = None  # None: loopback only, no login
    cfg: Any = None  # the cell's config, for the bins' geometry on the frame; None: taken from the daemon's status
    push_every: float = 1.0  # s between server-sent snapshots


def clean(value: Any) -> Any:
    """JSON for a browser: NaN and infinities (which JSON.parse refuses) as null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    return value


def _json(data: Any, status: int = 200) -> JSONResponse:
    return JSONResponse(clean(data), status_code=status)


def _refuse(status: int, error: str) -> JSONResponse:
    return JSONResponse({"ok": False, "error": error}, status_code=status)


class Geometry:
    """The config whose bins are drawn: the one given, else the one the running daemon says it loaded."""

    def __init__(self, cfg):
        self.cfg, self._tried = cfg, cfg is not None

    def resolve(self, status: dict[str, Any]):
        if not self._tried and status.get("config"):
            self._tried = True
            try:
                from cell.config import load_config
                self.cfg = load_config(status["config"])
            except Exception:  # a config the daemon has moved or changed since: the frame is drawn without bins
                self.cfg = None
        return self.cfg


def create_app(settings: WebSettings) -> FastAPI:
    app = FastAPI(title="DbP cell", docs_url=None, redoc_url=None, openapi_url=None)
    sessions = security.Sessions()
    snapshots = Snapshots(settings.data_dir)
    geometry = Geometry(settings.cfg)
    frames = FrameCache(settings.data_dir, settings.cfg)
    token = settings.token

    def set_session_cookie(response: Response, req: Request, sid: str) -> None:
        response.set_cookie(security.COOKIE, sid, httponly=True, samesite="strict", path="/",
                            secure=req.url.scheme == "https", max_age=int(security.SESSION_TTL_S))

    @app.middleware("http")
    async def guard(req: Request, call_next):
        if not security.host_allowed(req.headers.get("host"), settings.host):
            return _refuse(400, "refused: the Host header does not name this server's loopback address")
        session = sessions.get(req.cookies.get(security.COOKIE))
        req.state.session = session
        if req.url.path == "/login":
            response = await call_next(req)
            response.headers.update(HARDENING)
            return response
        authed = token is None or session is not None or security.token_matches(security.bearer(
            req.headers.get("authorization")), token)
        if not authed:
            if req.method == "GET" and req.url.path == "/":
                return RedirectResponse("/login", status_code=303)
            return _refuse(401, "not logged in: log in at /login, or send the token as `Authorization: Bearer`")
        response = await call_next(req)
        response.headers.update(HARDENING)
        return response

    # ---------------------------------------------------------------------------------- the page
    @app.get("/", response_class=HTMLResponse)
    async def page(req: Request):
        s, sid = req.state.session, None
        if s is None:  # loopback without a token, or a bearer client: the page's session starts here
            sid, s = sessions.new()
        html = (STATIC / "index.html").read_text().replace("__CSRF__", s.csrf)
        response = HTMLResponse(html, headers={"cache-control": "no-store"})
        if sid is not None:
            set_session_cookie(response, req, sid)
        return response

    def login_page(message: str = "", status: int = 200) -> HTMLResponse:
        html = (STATIC / "login.html").read_text().replace("__MESSAGE__", message)
        return HTMLResponse(html, status_code=status, headers={"cache-control": "no-store"})

    @app.get("/login", response_class=HTMLResponse)
    async def login_form(req: Request):
        if token is None or req.state.session is not None:
            return RedirectResponse("/", status_code=303)
        return login_page()

    @app.post("/login")
    async def login(req: Request):
        if token is None:
            return RedirectResponse("/", status_code=303)
        if not security.same_origin(req.headers.get("origin"), req.headers.get("referer"), req.headers.get("host")):
            return _refuse(403, "refused: the login did not come from this server's page (Origin)")
        body = await req.body()
        given = parse_qs(body[:MAX_LOGIN_BODY].decode("utf-8", "replace")).get("token", [None])[0]
        if not security.token_matches(given, token):
            await asyncio.sleep(0.5)  # a guesser gets two tries a second per connection
            return login_page("Wrong token.", 401)
        response = RedirectResponse("/", status_code=303)
        set_session_cookie(response, req, sessions.new()[0])
        return response

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    # ------------------------------------------------------------------------------------ data
    async def snapshot() -> dict[str, Any]:
        snap = await run_in_threadpool(snapshots.get)
        frames.cfg = geometry.resolve(snap["status"])
        return snap

    @app.get("/api/state")
    async def state():
        return _json(await snapshot())

    @app.get("/api/events")
    async def events(req: Request):
        async def stream():
            while not await req.is_disconnected():
                data = json.dumps(clean(await snapshot()), allow_nan=False)
                yield f"event: snapshot\ndata: {data}\n\n"
                await asyncio.sleep(settings.push_every)
        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"cache-control": "no-store", "x-accel-buffering": "no"})

    @app.get("/api/frame.png")
    async def frame(id: int):
        snap = await snapshot()
        png = await run_in_threadpool(frames.get, id, snap["pokes"])
        if png is None:
            return _refuse(404, f"record {id} has no readable frame")
        return Response(png, media_type="image/png", headers={"cache-control": "max-age=3600, private"})

    # ------------------------------------------------------------------------------- commands
    @app.post("/api/command/{name}")
    async def command(name: str, req: Request):
        s = req.state.session
        if s is None:
            return _refuse(403, "refused: a command needs a session (open the page, or log in)")
        if not security.token_matches(req.headers.get(security.CSRF_HEADER), s.csrf):
            return _refuse(403, "refused: missing or wrong CSRF token (reload the page)")
        if not security.same_origin(req.headers.get("origin"), req.headers.get("referer"), req.headers.get("host")):
            return _refuse(403, "refused: the command did not come from this server's page (Origin)")
        if name not in COMMANDS:
            return _refuse(404, f"unknown command {name!r}: one of {', '.join(COMMANDS)}")
        try:
            reply = await run_in_threadpool(request, settings.data_dir, name)
        except ControlError as exc:  # the daemon's own reason, verbatim (or why it could not be reached)
            return _refuse(409, str(exc))
        message = reply.get("message") or f"accepted (cell was {str(reply.get('state', '?')).replace('_', ' ')})"
        return _json({"ok": True, "cmd": name, "message": message, "state": reply.get("state")})

    return app
