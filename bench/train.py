"""Training samples/s, in memory against streamed from a store, and inference latency.

The work is cell.evaluation.perf.train's; this entry point only runs it: `python bench/train.py --help`."""

import sys

from cell.evaluation.perf.train import main

if __name__ == "__main__":
    sys.exit(main())
