"""The promoted model closing the loop (issue 15): one table, ratios from one run.

The work is cell.evaluation.closed_loop's; this entry point only runs it: `python bench/closed_loop.py --help`."""

import sys

from cell.evaluation.closed_loop import main

if __name__ == "__main__":
    sys.exit(main())
