"""Peak contact force against probe speed, in the sim and through ur_rtde on the UR emulator at real time (issue 26).

The work is cell.evaluation.probe_speed's; this entry point only runs it: `python bench/probe_speed.py --help`."""

import sys

from cell.evaluation.probe_speed import main

if __name__ == "__main__":
    sys.exit(main())
