"""`cell version` and `cell check-config`."""

from __future__ import annotations

import platform
import sys

from cell import __version__
from cell.config import ConfigError, load_config


def _version(args) -> int:
    print(f"cell {__version__} (Python {platform.python_version()})")
    return 0


def _check_config(args) -> int:
    """The schema, then everything `cell run` checks before it opens hardware (cell.preflight.preflight):
    a file this passes is one `run` starts on, short of a device that does not answer."""
    cfg = load_config(args.file)
    from cell.preflight import preflight
    problems, notes = preflight(cfg)
    for note in notes:
        print(f"cell: note: {note}", file=sys.stderr)
    if problems:
        raise ConfigError(f"{args.file}: `cell run` would refuse this configuration\n  " + "\n  ".join(problems))
    print(f"# {args.file}: valid")
    print(cfg.as_yaml(), end="")
    return 0


def register(sub) -> None:
    p = sub.add_parser("version", help="print the version")
    p.set_defaults(func=_version)
    p = sub.add_parser("check-config", help="validate a config file (everything `run` checks before it opens "
                                            "hardware) and print it resolved")
    p.add_argument("file", help="YAML config, e.g. config/sim.yaml")
    p.set_defaults(func=_check_config)
