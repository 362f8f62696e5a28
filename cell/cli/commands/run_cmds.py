"""`cell run` (the collection daemon) and the operator's `status`, `pause`, `resume`, `stop`, `reset-bins`."""

from __future__ import annotations

import errno
import json
import sys
from pathlib import Path

from cell.config import load_config
from cell.control import ControlError, request

DEFAULT_CONFIG = "config/sim.yaml"
_NOT_WRITABLE = {errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOSPC, errno.EDQUOT}  # a data dir cell run cannot write


def _user_error(msg: str, status: int = 1):
    from cell.errors import UserError
    return UserError(msg, status)


def data_dir_of(args) -> Path:
    """--data wins; else the config's data directory."""
    if getattr(args, "data", None):
        return Path(args.data)
    return Path(load_config(args.config).cell.data_dir)


def _run(args) -> int:
    from cell.control import ControlError as CErr
    from cell.control import data_dir_problem
    from cell.daemon import Daemon, UnsafeConfig
    from store import StoreError
    if args.max_picks is not None and args.max_picks < 1:
        raise _user_error(f"--max-picks {args.max_picks}: give 1 or more (or leave it out to run until stopped)", 2)
    cfg = load_config(args.config)
    problem = data_dir_problem(args.data, "--data") if args.data else data_dir_problem(cfg.cell.data_dir)
    if problem:
        raise _user_error(f"{args.config}: {problem}" if not args.data else problem, 2)
    try:
        daemon = Daemon(cfg, data_dir=args.data, max_picks=args.max_picks)
    except UnsafeConfig as exc:
        raise _user_error(str(exc), 2)
    except (StoreError, CErr) as exc:  # a running daemon's store, a damaged or foreign directory, a stray where
        raise _user_error(str(exc))    # the socket goes: nothing touched
    except OSError as exc:
        data = Path(args.data or cfg.cell.data_dir).expanduser().absolute()
        where = Path(exc.filename).absolute() if isinstance(exc.filename, str) else None
        if exc.errno not in _NOT_WRITABLE or where is None or not (where.is_relative_to(data) or data.is_relative_to(where)):
            raise _refused(args, cfg, exc) from None
        # The config is fine; its data directory cannot be written (a read-only or full filesystem): run time.
        raise _user_error(f"{where}: cannot write ({exc.strerror}): `cell run` needs a writable data directory "
                          f"({data}); nothing was written", 1) from None
    except Exception as exc:  # a robot model or driver the config names cannot be built: what check-config says
        raise _refused(args, cfg, exc) from None
    try:
        code = daemon.run()
    except (CErr, StoreError) as exc:
        raise _user_error(str(exc))
    if code == 130:  # SIGINT: stopped gracefully, as a stop would
        raise KeyboardInterrupt
    return code


def _refused(args, cfg, exc: Exception):
    """What check-config says of a config `cell run` could not build."""
    from cell.preflight import preflight
    problems = preflight(cfg)[0] or [f"{type(exc).__name__}: {exc}"]
    return _user_error(f"{args.config}: `cell run` refuses this configuration:\n  " + "\n  ".join(problems), 2)


def _send(cmd: str):
    def run(args) -> int:
        try:
            reply = request(data_dir_of(args), cmd)
        except ControlError as exc:
            raise _user_error(str(exc))
        if reply.get("message"):  # nothing to do: the cell is already where the command would take it
            print(f"{cmd}: {reply['message']}")
        else:
            print(f"{cmd}: accepted (cell was {reply['state']})")
        return 0
    return run


def _status(args) -> int:
    try:
        s = request(data_dir_of(args), "status")
    except ControlError as exc:
        raise _user_error(str(exc), 3)
    s.pop("ok", None)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    r = s["retrain"]
    m = r.get("model_metrics") or {}
    lines = [
        f"cell {s['cell_id']}  state: {s['state']}" + (f"  ({s['reason']})" if s.get("reason") else ""),
        f"picks this run: {s['picks']}   records in store: {s['records']}"
        + (f" (+{s['queued']} queued for the writer)" if s.get("queued") else ""),
        f"success rate: {s['success_rate']:.1%}   picks/hour: {s['picks_per_hour']:.0f}",
        _cell_time_line(s),
        _recent_line(s.get("recent")),
        f"pick bin: {s['pick_bin']}   place bin: {s['place_bin']}   episode: {s['episode']}   swaps: {s['swaps']}",
        f"training: {'running' if r['running'] else 'idle'}   last retrain: {r['last'].get('status', 'never')}",
    ]
    last = r.get("last") or {}
    if last.get("registered"):  # why the last retrain's model is or is not the one the cell uses
        lines.append(f"last retrain's model {last['registered']}: {'promoted' if last.get('promoted') else 'not promoted'}"
                     f" ({last.get('promotion') or 'no reason recorded'})")
    if "val_rmse_mm" in m:  # what promotion decided on; the test split is the report's
        lines.append(f"model {r['model_version']}: validation RMSE {m['val_rmse_mm']:.1f} mm (raw sensor "
                     f"{m.get('val_sensor_rmse_mm', float('nan')):.1f} mm on the same {m.get('val_n', '?')} picks)")
        if m.get("val_baseline_rmse_mm") is not None:
            lines.append(f"  best sensor baseline {m['val_baseline']}: {m['val_baseline_rmse_mm']:.1f} mm against the model's "
                         f"{m['val_baseline_model_rmse_mm']:.1f} mm on the same {m.get('val_baseline_n', '?')} validation picks")
    if "test_rmse_mm" in m:
        lines.append(("  " if "val_rmse_mm" in m else f"model {r['model_version']}: ") + f"test RMSE {m['test_rmse_mm']:.1f} "
                     f"mm (raw sensor {m.get('sensor_rmse_mm', float('nan')):.1f} mm on the same {m.get('test_n', '?')} picks)")
    print("\n".join(lines))
    return 0


def _cell_time_line(s: dict) -> str:
    """The rate on the cell's own clock (simulated in sim) beside the wall-clock rate, how often the model's depth
    guided the approach, and how many pokes took a missed poke's frame instead of their own capture."""
    wall = f"wall {s['picks_per_hour']:,.0f}/h"
    if s.get("seconds_per_pick_cell") is None:
        line = f"cell time: no picks yet ({s.get('cell_seconds', 0.0):.1f} s in attempts), {wall}"
    else:
        line = f"cell time: {s['picks_per_cell_hour']:,.0f} picks/cell-hour ({s['seconds_per_pick_cell']:.1f} s/pick), {wall}"
    if s.get("model_loaded") is not None or s.get("guided"):
        n = s.get("overshoots", 0)
        line += f"; guided approaches {s.get('guided_share', 0.0):.0%} ({n} overshoot{'' if n == 1 else 's'})"
    if s.get("reused"):
        line += f"; on a missed poke's frame {s['reused_share']:.0%}"
    return line


def _recent_line(r: dict | None) -> str:
    """Pokes and seals per cell-hour over the store's latest records, on their frames' stamps (cell.throughput)."""
    if not r or not r.get("pokes"):
        return f"recent records: too few timed records for a rate ({(r or {}).get('records', 0)} in the window)"
    gaps = f"; {r['breaks']} gap{'' if r['breaks'] == 1 else 's'} left out (pauses, restarts)" if r.get("breaks") else ""
    return (f"last {r['records']} records: {r['pokes_per_cell_hour']:,.0f} pokes/cell-hour, {r['seals_per_cell_hour']:,.0f} "
            f"seals/cell-hour ({r['pokes']} pokes, {r['seals']} sealed, in {r['cell_seconds'] / 60:.1f} min of frame "
            f"stamps{gaps})")


def _reset_bins(args) -> int:
    ddir = data_dir_of(args)
    try:
        if not args.confirm:
            reply = request(ddir, "reset-bins")
            if reply.get("message"):  # a reset requested earlier is still pending
                print(reply["message"][0].upper() + reply["message"][1:])
            else:
                print("The cell finishes its attempt, parks and waits: refill the pick bin (A) and empty bin B.")
            if not args.yes:
                if not sys.stdin.isatty():
                    print("Then confirm with: cell reset-bins --confirm")
                    return 0
                input("Press Enter when the bins are ready... ")
        request(ddir, "confirm-reset")
    except ControlError as exc:
        raise _user_error(str(exc))
    print("reset confirmed: a new episode starts")
    return 0


def _where(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--config", default=DEFAULT_CONFIG, help=f"config file (default {DEFAULT_CONFIG})")
    g.add_argument("--data", help="data directory of the running cell (overrides the config's)")


def register(sub) -> None:
    p = sub.add_parser("run", help="run the collection daemon in the foreground")
    p.add_argument("--config", default=DEFAULT_CONFIG, help=f"config file (default {DEFAULT_CONFIG})")
    p.add_argument("--data", help="data directory (overrides cell.data_dir)")
    p.add_argument("--max-picks", type=int, help="stop after this many picks")
    p.set_defaults(func=_run)
    p = sub.add_parser("status", help="show the running cell's state")
    _where(p)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_status)
    for name, text in (("pause", "pause after the current attempt"), ("resume", "resume (recovers a protective stop)"),
                       ("stop", "finish the current attempt, park, and exit")):
        p = sub.add_parser(name, help=text)
        _where(p)
        p.set_defaults(func=_send(name))
    p = sub.add_parser("reset-bins", help="operator bin reset: park, wait for refill, start a new episode")
    _where(p)
    p.add_argument("--yes", action="store_true", help="confirm at once (the bins are already refilled)")
    p.add_argument("--confirm", action="store_true", help="confirm a reset requested earlier")
    p.set_defaults(func=_reset_bins)
