"""The simulated cell's poke cycle and scene reset; --rmse: the raw sensor's RMSE per item set.

The work is cell.evaluation.perf.sim's; this entry point only runs it: `python bench/sim.py --help`."""

import sys

from cell.evaluation.perf.sim import main

if __name__ == "__main__":
    sys.exit(main())
