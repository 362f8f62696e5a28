"""`cell data info`, `verify` and `recover` (`export` and `view` are in export_cmds.py)."""

from __future__ import annotations

import json
import sqlite3

from store import QUARANTINE, Store, StoreError, recover


def _open(path):
    from cell.errors import UserError
    try:
        return Store.open(path, readonly=True)
    except StoreError as exc:
        raise UserError(str(exc), 2)


def _info(args) -> int:
    with _open(args.dir) as store:
        info = store.info()
    from model.data import DataError, split_counts
    try:
        info["training_splits"] = split_counts(args.dir)
    except DataError as exc:  # the store's own counts above still stand
        info["training_splits"] = {"error": str(exc)}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['path']}: {info['records']} records, {info['successes']} successes "
          f"({info['success_rate']:.1%}), {info['episodes']} episodes, cells {', '.join(info['cells']) or '-'}")
    for split in ("train", "test"):
        s = info["splits"].get(split, {"records": 0, "successes": 0})
        print(f"  {split:5s}: {s['records']} records, {s['successes']} successes")
    print("  stop reasons: " + ", ".join(f"{k} {v}" for k, v in sorted(info["stop_reasons"].items())))
    t = info["training_splits"]
    if "error" in t:
        print(f"  as training reads it: {t['error']}")
    else:
        print(f"  as training reads it (usable pokes, without {', '.join(t['excluded_reasons']) or 'nothing'}): "
              f"train {t['train']}, validation {t['val']} (by {t['val_by']}: used for early stopping and promotion), "
              f"test {t['test']} (read once, for the report)")
    return 0


def _verify(args) -> int:
    with _open(args.dir) as store:
        problems = store.verify()
        try:
            n = len(store)
        except sqlite3.DatabaseError:
            n = 0
        stray = store.unreferenced_files()
    if stray:
        print(f"note: {len(stray)} frame file(s) that no record references (an attempt cut off before its "
              f"commit, moved to {QUARANTINE}/ by the next `cell run`, or files that are not the store's):")
        for rel in stray[:20]:
            print(f"  {rel}")
        if len(stray) > 20:
            print(f"  ... and {len(stray) - 20} more")
    if problems:
        for p in problems:
            print(p)
        print(f"{args.dir}: {len(problems)} problem(s) in {n} records")
        return 1
    print(f"{args.dir}: all {n} records complete")
    return 0


def _recover(args) -> int:
    from cell.errors import UserError
    try:
        counts = recover(args.dir)
    except StoreError as exc:
        raise UserError(str(exc), 1) from None
    if counts["damaged_database"]:
        print(f"the damaged database was set aside as {counts['damaged_database']} (not deleted)")
    print(f"{args.dir}: {counts['recovered']} records rebuilt from their frame files, {counts['present']} "
          f"already present, {counts['records']} records now")
    if counts["no_metadata"] or counts["unreadable"] or counts["refused"]:
        print(f"  not recoverable: {counts['no_metadata']} frame files without metadata (written before it "
              f"was stored in them), {counts['unreadable']} unreadable or in the way, {counts['refused']} whose "
              f"metadata is not a record of this store (left where they are):")
        for problem in counts["problems"][:20]:
            print(f"  {problem}")
        if len(counts["problems"]) > 20:
            print(f"  ... and {len(counts['problems']) - 20} more")
    if counts["not_rebuilt"]:
        print(f"  {counts['not_rebuilt']} record(s) the old checkpoint counted have no frame file left to rebuild "
              f"them from; the new checkpoint counts what is here")
    return 0


def _geometry(args) -> int:
    """Writes the config's cell geometry into a store's meta (a store collected before the daemon wrote it)."""
    from cell.config import load_config
    from cell.errors import UserError
    from cell.safety import cell_geometry
    from model.geometry import META_KEY

    cfg = load_config(args.config)
    geom = cell_geometry(cfg)
    if args.max_item_height is not None:
        if not 0 < args.max_item_height <= 2.0:
            raise UserError(f"--max-item-height: must be in (0, 2] m (got {args.max_item_height})", 2)
        geom = type(geom)(geom.bins, geom.T_base_cam, args.max_item_height)
    try:
        with Store.open(args.dir) as store:
            if not len(store):
                raise UserError(f"{args.dir}: holds no records; a store gets its geometry when `cell run` starts on it", 2)
            rows = list(store.rows(("T_base_cam",)))
            import numpy as np

            off = max(float(np.abs(np.asarray(r["T_base_cam"], float).reshape(4, 4) - geom.T_base_cam).max()) for r in rows)
            if off > 1e-6 and not args.force:
                raise UserError(f"{args.dir}: its records' T_base_cam differ from {args.config}'s camera.T_base_cam by up to "
                                f"{off:.4g}: not this cell's config? (--force writes it anyway)", 2)
            store.set_meta(META_KEY, geom.to_meta())
    except StoreError as exc:
        raise UserError(str(exc), 2) from None
    print(f"{args.dir}: {META_KEY} written from {args.config} (bins A, B; max item height "
          f"{'default' if geom.max_item_height is None else f'{geom.max_item_height:g} m'})")
    return 0


def register(sub) -> None:
    p = sub.add_parser("data", help="inspect and verify a dataset store")
    dsub = p.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    q = dsub.add_parser("info", help="counts by split, success rate, episodes")
    q.add_argument("dir", help="the store directory")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_info)
    q = dsub.add_parser("verify", help="exit 0 only when every record is complete")
    q.add_argument("dir", help="the store directory")
    q.set_defaults(func=_verify)
    q = dsub.add_parser("recover", help="rebuild missing records from the frame files' own metadata "
                                        "(a damaged or lost database); the cell must be stopped")
    q.add_argument("dir", help="the store directory")
    q.set_defaults(func=_recover)
    q = dsub.add_parser("geometry", help="write a config's cell geometry (bins, camera pose) into a store's meta, for a "
                                         "store collected before the daemon wrote it; the cell must be stopped")
    q.add_argument("dir", help="the store directory (work on a copy of a store you share)")
    q.add_argument("--config", required=True, help="the cell config the store was collected with")
    q.add_argument("--max-item-height", type=float, default=None, help="m above the floor (default: the config's "
                   "bins.max_item_height, else model.geometry's default)")
    q.add_argument("--force", action="store_true", help="write it even where the records' camera pose differs")
    q.set_defaults(func=_geometry)
    from cell.commands.export_cmds import register_data

    register_data(dsub)
