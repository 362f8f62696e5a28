"""The controller's overhead per pick and the store's write rate.

The work is cell.evaluation.perf.loop's; this entry point only runs it: `python bench/loop.py --help`."""

import sys

from cell.evaluation.perf.loop import main

if __name__ == "__main__":
    sys.exit(main())
