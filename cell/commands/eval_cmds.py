"""`cell benchmark` (Table I on the simulated cell)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from cell.errors import UserError


def _say(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} {msg}", file=sys.stderr, flush=True)


def _benchmark(args) -> int:
    from cell.benchmark import run_benchmark
    try:
        results = run_benchmark(args.preset, Path(args.out), args.seed, Path(args.items) if args.items else None, _say)
    except (ValueError, FileNotFoundError) as exc:
        raise UserError(str(exc), 2)
    from model.report import table_markdown
    print(table_markdown(results))
    return 0


def register(sub) -> None:
    from cell.benchmark import PRESETS
    p = sub.add_parser("benchmark", help="reproduce the paper's Table I on the simulated cell")
    p.add_argument("--preset", required=True, choices=sorted(PRESETS),
                   help="; ".join(f"{k}: {v.note}" for k, v in PRESETS.items()))
    p.add_argument("--out", required=True, help="output folder (report.md, results.json, figures/, data/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--items", help="an item set YAML to benchmark instead of consumer and adversarial")
    p.set_defaults(func=_benchmark)
