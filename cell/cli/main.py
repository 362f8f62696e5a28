"""`cell`: the operator's command line. Each subcommand lives in a small module that registers itself
here; errors meant for a person (bad config, missing data) print one message and exit non-zero.

Only the standard library is imported before `main` watches for SIGINT: a Ctrl-C at any instant, the first
seconds of imports included (where an extension module turns it into "ImportError: initialization failed"),
is "cell: interrupted" and exit 130."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading

from cell.errors import UserError

# Modules with a `register(subparsers)` function, in the order `cell --help` lists them.
COMMAND_MODULES = [
    "cell.cli.commands.basic",
    "cell.cli.commands.run_cmds",
    "cell.cli.commands.web_cmd",
    "cell.cli.commands.data_cmds",
    "cell.cli.commands.view_cmd",
    "cell.cli.commands.arm_cmds",
    "cell.cli.commands.camera_cmds",
    "cell.cli.commands.model_cmds",
    "cell.cli.commands.eval_cmds",
    "cell.cli.commands.calibrate_cmds",
    "cell.cli.commands.bringup_cmds",
    "cell.cli.commands.gripper_cmds",
    "cell.cli.commands.init_cmd",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cell", description="Depth-by-Poking cell controller: collect pokes, train, evaluate.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


@contextlib.contextmanager
def _watching_sigint():
    """Yields a list that holds True once SIGINT came; the signal still raises KeyboardInterrupt, but
    whatever that turns into on its way up (an ImportError, a UserError), the caller knows it was Ctrl-C."""
    seen: list[bool] = []
    if threading.current_thread() is not threading.main_thread():  # main() called from a test's thread
        yield seen
        return

    def on_sigint(signum, frame):
        seen.append(True)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield seen
    finally:
        signal.signal(signal.SIGINT, previous)


def main(argv: list[str] | None = None) -> int:
    with _watching_sigint() as interrupted:
        try:
            from cell.config import ConfigError  # noqa: F401 (pydantic and the sections: after SIGINT is watched)
            args = build_parser().parse_args(argv)
            return int(args.func(args) or 0)
        except Exception as exc:
            if interrupted:  # a Ctrl-C turned into something else on its way up
                return _interrupted()
            return _report(exc)
        except KeyboardInterrupt:
            return _interrupted()


def _interrupted() -> int:
    print("cell: interrupted", file=sys.stderr)
    return 130


def _report(exc: Exception) -> int:
    """An error meant for a person: one line and its exit status; anything else is a bug, raised."""
    from cell.config import ConfigError
    if isinstance(exc, ConfigError):
        print(f"cell: {exc}", file=sys.stderr)
        return 2
    if isinstance(exc, UserError):
        print(f"cell: {exc}", file=sys.stderr)
        return exc.status
    if isinstance(exc, BrokenPipeError):  # `cell ... | head`: the reader has gone, and so has anyone to tell
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    raise exc


if __name__ == "__main__":
    sys.exit(main())
