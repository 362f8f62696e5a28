"""`cell data info` and `cell data verify`."""

from __future__ import annotations

import json

from cell.store import Store, StoreError


def _open(path):
    from cell.errors import UserError
    try:
        return Store.open(path, readonly=True)
    except StoreError as exc:
        raise UserError(str(exc), 2)


def _info(args) -> int:
    with _open(args.dir) as store:
        info = store.info()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['path']}: {info['records']} records, {info['successes']} successes "
          f"({info['success_rate']:.1%}), {info['episodes']} episodes, cells {', '.join(info['cells']) or '-'}")
    for split in ("train", "test"):
        s = info["splits"].get(split, {"records": 0, "successes": 0})
        print(f"  {split:5s}: {s['records']} records, {s['successes']} successes")
    print("  stop reasons: " + ", ".join(f"{k} {v}" for k, v in sorted(info["stop_reasons"].items())))
    return 0


def _verify(args) -> int:
    with _open(args.dir) as store:
        problems = store.verify()
        n = len(store)
    if problems:
        for p in problems:
            print(p)
        print(f"{args.dir}: {len(problems)} problem(s) in {n} records")
        return 1
    print(f"{args.dir}: all {n} records complete")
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
