"""`cell benchmark` (Table I on the simulated cell)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from cell.errors import UserError


def _say(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} {msg}", file=sys.stderr, flush=True)


def _benchmark(args) -> int:
    from cell.evaluation.benchmark import run_benchmark
    from settings.yaml_read import parse_set  # the one --set parser
    try:
        results = run_benchmark(args.preset, Path(args.out), args.seed, Path(args.items) if args.items else None, _say,
                                training=parse_set(args.set, "pretrained=weights/resnet101.pt"))
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        raise UserError(str(exc), 2)
    from cell.evaluation.report import table_markdown
    print(table_markdown(results))
    return 0


def _eval(args) -> int:
    from cell.evaluation.benchmark import evaluate_store
    from store import Store, StoreError
    try:
        Store.open(args.data, readonly=True).close()
        results = evaluate_store(Path(args.data), Path(args.out), _say)
    except (ValueError, StoreError) as exc:
        raise UserError(str(exc), 2)
    from cell.evaluation.report import table_markdown
    print(table_markdown(results))
    from model.registry import METRIC, Registry, score
    reg = Registry(args.data)
    current = (reg.current() or {}).get("version")
    for m in results["meta"]["models"]:
        # What promotion compared (validation, or a legacy version's test RMSE); the test RMSE is the report.
        chosen, key = score(reg.get(m["version"]).get("metrics"))
        on = "-" if chosen is None else f"{chosen:.1f} mm"
        print(f"model {m['version']}: RMSE {m['rmse_mm']:.1f} mm, MAE {m['mae_mm']:.1f} mm on {m['n']} test picks; "
              f"promotion saw {'validation' if key == METRIC else 'test (it predates the validation split)'} RMSE {on}"
              f"{' (the current model)' if m['version'] == current else ''}")
    print(f"report: {Path(args.out) / 'report.md'}")
    return 0


def register(sub) -> None:
    from cell.evaluation.benchmark import PRESETS
    p = sub.add_parser("benchmark", help="reproduce the paper's Table I on the simulated cell")
    p.add_argument("--preset", required=True, choices=sorted(PRESETS),
                   help="; ".join(f"{k}: {v.note}" for k, v in PRESETS.items()))
    p.add_argument("--out", required=True, help="output folder (report.md, results.json, figures/, data/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--items", help="an item set YAML to benchmark instead of consumer and adversarial")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a training setting of the preset for every model, e.g. --set pretrained=PATH "
                        "(paper-sim gives no pretrained weights otherwise) or --set epochs=40")
    p.set_defaults(func=_benchmark)
    p = sub.add_parser("eval", help="sensor baselines and the registry's models on a collected store")
    p.add_argument("--data", required=True, help="a store a cell collected")
    p.add_argument("--out", required=True, help="output folder (report.md, results.json, figures/)")
    p.set_defaults(func=_eval)
