"""The operator's command line, `cell` (entry point `cell.cli.main:main`, also `python -m cell.cli`): the
parser and its error reporting in `main`, one module per command group in `commands/`. Above the runtime,
bring-up, evaluation and the tools, which it calls; nothing below imports it."""

from cell.cli.main import main  # noqa: F401 (a console script installed before the move names cell.cli:main)
