"""`cell view --rerun`: the running cell in Rerun, read from its data directory's store as records land."""

from __future__ import annotations

from cell.errors import UserError


def _view(args) -> int:
    from cell.cli.commands.export_cmds import progress_bar
    from cell.cli.commands.run_cmds import data_dir_of
    from cell.tools.rerun_log import follow

    if not args.rerun:
        raise UserError("cell view: give --rerun (the only viewer so far)", 2)
    ddir = data_dir_of(args)
    if not ddir.is_dir():
        raise UserError(f"{ddir}: no such data directory", 2)
    with progress_bar(None, f"following {ddir}") as bar:
        n = follow(ddir, save=args.save, poll_s=args.poll, max_pokes=args.max_pokes, progress=bar.update)
    print(f"{ddir}: {n} pokes logged" + (f" to {args.save}" if args.save else ""))
    return 0


def register(sub) -> None:
    from cell.cli.commands.run_cmds import _where

    p = sub.add_parser("view", help="follow the running cell in Rerun (reads its store, never the pick loop)")
    _where(p)
    p.add_argument("--rerun", action="store_true", help="log to Rerun (spawns its viewer unless --save)")
    p.add_argument("--save", metavar="FILE.rrd", help="write the recording to FILE.rrd instead of showing it")
    p.add_argument("--poll", type=float, default=1.0, help="seconds between looks for new records (default 1)")
    p.add_argument("--max-pokes", type=int, help="stop after logging this many (default: until Ctrl-C)")
    p.set_defaults(func=_view)
