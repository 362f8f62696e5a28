"""`cell calibrate ...`: the bring-up calibrations, each writing what it found into the cell's YAML
(cell.config.write_config: comments kept, diff shown, asked first, `--yes` for scripts).

- `cell calibrate hand-eye`: T_base_cam from a ChArUco board (cell/cli/commands/handeye_cmd.py);
- `cell calibrate tcp`: the cup's effective tool z and the floor plane from pokes (cell/cli/commands/tcp_cmd.py).
"""

from __future__ import annotations

import importlib

# Modules with a `register(calibrate_subparsers)` function, in the order `cell calibrate --help` lists them.
CALIBRATIONS = ["cell.cli.commands.handeye_cmd", "cell.cli.commands.tcp_cmd"]


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="bring-up calibrations (hand-eye, tool), written into the cell's YAML")
    cal = p.add_subparsers(dest="calibrate_command", metavar="CALIBRATION", required=True)
    for name in CALIBRATIONS:
        importlib.import_module(name).register(cal)
