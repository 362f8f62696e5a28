"""The real ur_rtde driver against the UR emulator: connect, commands, label depth, whole pokes.

The work is cell.evaluation.perf.ur_driver's; this entry point only runs it: `python bench/bench_ur_driver.py --help`."""

import sys

from cell.evaluation.perf.ur_driver import main

if __name__ == "__main__":
    sys.exit(main())
