"""The closed-loop bench's timing runs again on another sim seed, with its trained models.

The work is cell.evaluation.closed_loop_recheck's; this entry point only runs it: `python bench/closed_loop_recheck.py --help`."""

import sys

from cell.evaluation.closed_loop_recheck import main

if __name__ == "__main__":
    sys.exit(main())
