"""Training recipes with and without what calibration knows, on VALIDATION pokes (issue 24).

The work is cell.evaluation.geometry_ab's; this entry point only runs it: `python bench/geometry_ab.py --help`."""

import sys

from cell.evaluation.geometry_ab import main

if __name__ == "__main__":
    sys.exit(main())
