"""kill -9 of the daemon (and of `cell data recover`, and during a reset): what was lost.

The work is cell.evaluation.soak.kill's; this entry point only runs it: `python bench/soak_kill.py --help`."""

import sys

from cell.evaluation.soak.kill import main

if __name__ == "__main__":
    sys.exit(main())
