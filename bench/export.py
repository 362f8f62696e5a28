"""`cell data export`: pokes/s, size against the store's, peak RSS.

The work is cell.evaluation.perf.export's; this entry point only runs it: `python bench/export.py --help`."""

import sys

from cell.evaluation.perf.export import main

if __name__ == "__main__":
    sys.exit(main())
