"""`cell version` and `cell check-config`."""

from __future__ import annotations

import platform

from cell import __version__
from cell.config import load_config


def _version(args) -> int:
    print(f"cell {__version__} (Python {platform.python_version()})")
    return 0


def _check_config(args) -> int:
    cfg = load_config(args.file)
    print(f"# {args.file}: valid")
    print(cfg.as_yaml(), end="")
    return 0


def register(sub) -> None:
    p = sub.add_parser("version", help="print the version")
    p.set_defaults(func=_version)
    p = sub.add_parser("check-config", help="validate a config file and print it resolved")
    p.add_argument("file", help="YAML config, e.g. config/sim.yaml")
    p.set_defaults(func=_check_config)
