"""`model.train`'s command line, importable without torch: `python -m model.train` parses it, and `cell
train` puts the same arguments on its subcommand (with its own `--config` help, plus `--nproc`), so a flag
and its default are written once.

By default the model is registered in the first store's `registry/` (`--registry DIR`: another registry,
`--no-registry`: none), and promoted if it beats the current one (`--promote`).
"""

from __future__ import annotations

import argparse
import json

from model.config import TrainConfig

DESCRIPTION = "Train the DbP network on stores' train splits, evaluate on their test splits, register the result."
CONFIG_HELP = "cell config (its training: section) or a training-only YAML/JSON"


def add_arguments(p: argparse.ArgumentParser, *, config_help: str = CONFIG_HELP) -> argparse.ArgumentParser:
    """Put model.train's arguments on `p` (a parser or a subcommand's); returns `p`."""
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset store(s) to train on")
    p.add_argument("--config", help=config_help)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a training setting, e.g. epochs=5")
    p.add_argument("--out", help="work directory (default DATA/training/current)")
    p.add_argument("--registry", nargs="?", const=True, metavar="DIR",
                   help="the registry to add the model to (default: the first store's registry/)")
    p.add_argument("--no-registry", dest="registry", action="store_false", help="do not register the model")
    p.set_defaults(registry=True)
    p.add_argument("--promote", choices=("if_better", "always", "never"), default="if_better",
                   help="make the new model the current one: if its validation RMSE beats the current's (default), "
                        "always, or never")
    p.add_argument("--no-resume", action="store_true", help="ignore an unfinished checkpoint in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def build_parser() -> argparse.ArgumentParser:
    return add_arguments(argparse.ArgumentParser(prog="python -m model.train", description=DESCRIPTION))


def command_line(args: argparse.Namespace, cfg: TrainConfig) -> list[str]:
    """The arguments of `-m model.train` that repeat `args` with every setting of `cfg` spelled out as a
    `--set` (what `cell train --nproc N` hands torchrun, `cfg` coming from the cell's config)."""
    argv = ["--data", *args.data]
    argv += [x for k, v in cfg.to_dict().items() for x in ("--set", f"{k}={json.dumps(v)}")]
    argv += ["--out", args.out] if args.out else []
    if args.registry is True:
        argv += ["--registry"]
    elif args.registry:
        argv += ["--registry", str(args.registry)]
    else:
        argv += ["--no-registry"]
    argv += ["--promote", args.promote]
    argv += (["--no-resume"] if args.no_resume else []) + (["--quiet"] if args.quiet else [])
    return argv
