"""Where the labels' tails come from (issue 24): the cup's physics read at the label's pixel, at the commanded pixel,
and on the sim's true depth, on train or validation pokes. The work is cell.evaluation.label_pixel's; this entry
point only runs it: `python bench/label_pixel.py --help`."""

import sys

from cell.evaluation.label_pixel import main

if __name__ == "__main__":
    sys.exit(main())
