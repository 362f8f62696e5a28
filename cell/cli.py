"""`cell`: the operator's command line. Each subcommand lives in a small module that registers itself
here; errors meant for a person (bad config, missing data) print one message and exit non-zero."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from cell.config import ConfigError
from cell.errors import UserError

# Modules with a `register(subparsers)` function, in the order `cell --help` lists them.
COMMAND_MODULES = [
    "cell.commands.basic",
    "cell.commands.run_cmds",
    "cell.commands.data_cmds",
    "cell.commands.view_cmd",
    "cell.commands.arm_cmds",
    "cell.commands.camera_cmds",
    "cell.commands.model_cmds",
    "cell.commands.eval_cmds",
    "cell.commands.calibrate_cmds",
    "cell.commands.bringup_cmds",
    "cell.commands.gripper_cmds",
    "cell.commands.init_cmd",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cell", description="Depth-by-Poking cell controller: collect pokes, train, evaluate.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return 2
    except UserError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:
        print("cell: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `cell ... | head`: the reader has gone, and so has anyone to tell
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
