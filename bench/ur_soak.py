"""`cell run` through ur_rtde and the strict UR emulator, with faults injected.

The work is cell.evaluation.soak.ur's; this entry point only runs it: `python bench/ur_soak.py --help`."""

import sys

from cell.evaluation.soak.ur import main

if __name__ == "__main__":
    sys.exit(main())
