"""Microseconds per FK call, Pinocchio against a numpy DH implementation.

The work is cell.evaluation.perf.fk's; this entry point only runs it: `python bench/fk.py --help`."""

import sys

from cell.evaluation.perf.fk import main

if __name__ == "__main__":
    sys.exit(main())
