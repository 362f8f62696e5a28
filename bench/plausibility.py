"""The plausibility mask on the sensor baselines, on VALIDATION pokes (issue 24): every baseline fitted on the

The work is cell.evaluation.plausibility's; this entry point only runs it: `python bench/plausibility.py --help`."""

import sys

from cell.evaluation.plausibility import main

if __name__ == "__main__":
    sys.exit(main())
