"""Issue 26's walls: the wall fallbacks and guided share of the sensor-guided approach on the simulated cell.

The work is cell.evaluation.approach_walls's; this entry point only runs it: `python bench/approach_walls.py --help`."""

import sys

from cell.evaluation.approach_walls import main

if __name__ == "__main__":
    sys.exit(main())
