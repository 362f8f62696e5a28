"""The bring-up commands an integrator runs before the first unattended run, each moving the arm only
through SafeArm (cell/bringup/session.py):

- `cell teach bins`: where the bins are, by freedrive or by touches (cell/cli/commands/teach_cmd.py);
- `cell jog`: small Cartesian steps from the keys or from arguments (cell/cli/commands/jog_cmd.py);
- `cell poke`: one poke at a chosen pixel or point, its label beside the sensor's and the model's depth
  (cell/cli/commands/poke_cmd.py).

(`cell calibrate tcp` is with the other calibrations: cell/cli/commands/calibrate_cmds.py.)
"""

from __future__ import annotations

from cell.cli.commands import jog_cmd, poke_cmd, teach_cmd


def register(sub) -> None:
    for module in (teach_cmd, jog_cmd, poke_cmd):
        module.register(sub)
