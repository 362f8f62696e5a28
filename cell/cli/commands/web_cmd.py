"""`cell web`: the operator's page (cell/tools/web/), a process of its own beside the daemon."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

from cell.cli.commands.run_cmds import DEFAULT_CONFIG
from cell.errors import UserError

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8080


def _listen(host: str, port: int) -> socket.socket:
    """The listening socket, bound here so that a port in use is one line, not uvicorn's traceback."""
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    try:
        info = socket.getaddrinfo(host.strip("[]"), port, family, socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise UserError(f"--host {host}: not an address this machine can bind ({exc.strerror})", 2)
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(info[0][4])
    except OSError as exc:
        sock.close()
        raise UserError(f"cannot listen on {host}:{port}: {exc.strerror or exc}")
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def _web(args) -> int:
    from cell.tools.web.security import TokenError, is_loopback, read_token

    if not is_loopback(args.host) and not args.token_file:
        raise UserError(f"--host {args.host} is not a loopback address: the page would be open to the network; "
                        "give --token-file FILE (a secret of 16+ characters) to bind it", 2)
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port}: not a port number (0-65535)", 2)
    try:
        token = read_token(args.token_file) if args.token_file else None
    except TokenError as exc:
        raise UserError(str(exc), 2)
    cfg = None
    if args.config or not args.data:
        from cell.config import load_config
        cfg = load_config(args.config or DEFAULT_CONFIG)
    data_dir = Path(args.data) if args.data else Path(cfg.cell.data_dir)

    try:
        import uvicorn

        from cell.tools.web.app import WebSettings, create_app
    except ImportError as exc:  # installed without the web extra
        raise UserError(f"cell web needs FastAPI and uvicorn ({exc}): run scripts/install.sh, or pip install -e '.[web]'")
    app = create_app(WebSettings(data_dir=data_dir, host=args.host, token=token, cfg=cfg))
    sock = _listen(args.host, args.port)
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    print(f"cell web: serving http://{shown}:{port}/ for the cell on {data_dir}"
          f"{' (token required)' if token else ''}; Ctrl-C ends it", file=sys.stderr, flush=True)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", timeout_graceful_shutdown=2,
                                           access_log=False))
    server.run(sockets=[sock])
    return 0


def register(sub) -> None:
    p = sub.add_parser("web", help="the operator's web page (state, frame, pokes, models, alerts; pause, resume, "
                                   "stop, bin reset)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--config", help=f"the cell's config file (default {DEFAULT_CONFIG}): its data directory and bins")
    g.add_argument("--data", help="data directory of the cell (the bins are drawn from the config its daemon runs)")
    p.add_argument("--host", default=DEFAULT_HOST, help=f"address to listen on (default {DEFAULT_HOST}; another than "
                                                        "loopback needs --token-file)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0 picks a free one)")
    p.add_argument("--token-file", help="file holding the secret token the page's login asks for")
    p.set_defaults(func=_web)
