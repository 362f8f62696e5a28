"""`python -m cell.cli`: the `cell` command (the tests and bench scripts run it this way)."""

import sys

from cell.cli.main import main

sys.exit(main())
