"""`cell data export` (a store as a LeRobot dataset or plain Parquet) and `cell data view --rerun` (a store or
an export replayed in Rerun). The writing is `model.export`'s; this is the command line around it."""

from __future__ import annotations

import sys
from pathlib import Path

from cell.errors import UserError

EXPORT_MARK = "cell-data-export"  # the marker beside an export's folder (`cell.evaluation.bench_collect.made_here`)


def progress_bar(total: int, what: str):
    """A tqdm bar on stderr (a log line at the end where stderr is not a terminal)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=what, unit="poke", file=sys.stderr, disable=None, dynamic_ncols=True)


def _count(src: Path) -> int:
    from model.data import DataError, open_store

    try:
        with open_store(src) as s:
            return len(s)
    except DataError as exc:
        raise UserError(str(exc), 2) from None


def _export(args) -> int:
    from cell.evaluation.bench_collect import bench_out, made_here
    from model.export import ExportError, export, export_format
    from store import StoreError

    src, out = Path(args.dir), Path(args.out)
    if export_format(src):
        raise UserError(f"{src}: is an export already; export the store it came from", 2)
    n = _count(src)
    if out.resolve() == src.resolve() or src.resolve() in out.resolve().parents:
        raise UserError(f"--out {out}: inside the store {src}; choose a folder outside it", 2)
    existed = out.exists()
    try:
        bench_out(out, by=EXPORT_MARK)  # absent or empty: claimed; an earlier export of ours: replaced
    except FileExistsError as exc:
        raise UserError(str(exc), 1) from None
    try:
        with progress_bar(n, f"export {args.format}") as bar:
            res = export(src, out, args.format, progress=bar.update)
    except BaseException as exc:
        if not existed and out.is_dir() and not any(out.iterdir()):  # only the folder claimed above: unclaim it
            out.rmdir()
            made_here(out, EXPORT_MARK).unlink(missing_ok=True)
        if isinstance(exc, (ExportError, StoreError)):
            raise UserError(f"{exc}; {out} was left as it was", 1) from None
        raise
    mb = res["bytes"] / 1e6
    print(f"{out}: {res['frames']} pokes in {res['episodes']} episodes ({args.format}), {mb:.1f} MB, "
          f"{res['frames'] / max(res['seconds'], 1e-9):.0f} pokes/s; the dataset card is {out / 'README.md'}")
    return 0


def _view(args) -> int:
    from cell.tools.rerun_log import replay

    if not args.rerun:
        raise UserError("cell data view: give --rerun (the only viewer so far)", 2)
    n = _count(Path(args.dir))
    with progress_bar(n, "replay") as bar:
        logged = replay(Path(args.dir), save=args.save, model=args.model, progress=bar.update)
    print(f"{args.dir}: {logged} pokes logged" + (f" to {args.save}" if args.save else " to the Rerun viewer"))
    return 0


def register_data(dsub) -> None:
    """`export` and `view` under `cell data`."""
    from model.export import FORMATS

    q = dsub.add_parser("export", help="write a store as a LeRobot dataset or plain Parquet (with a dataset card)")
    q.add_argument("dir", help="the store directory")
    q.add_argument("--format", choices=FORMATS, default="lerobot",
                   help="lerobot: LeRobot's v3.0 layout, images in the Parquet files; parquet: one table plus PNG/NPZ files")
    q.add_argument("--out", required=True, help="the export's folder: absent or empty (or an earlier export, replaced)")
    q.set_defaults(func=_export)
    q = dsub.add_parser("view", help="replay a store or an export in Rerun")
    q.add_argument("dir", help="a store or an export")
    q.add_argument("--rerun", action="store_true", help="log to Rerun (spawns its viewer unless --save)")
    q.add_argument("--save", metavar="FILE.rrd", help="write the recording to FILE.rrd instead of showing it")
    q.add_argument("--model", help="also log this model's depth and sigma (a model file, registry or data directory)")
    q.set_defaults(func=_view)
