"""`cell calibrate hand-eye` (cell/cli/commands/handeye_cmd.py, which parses its options) in parts:

- `session`: the bring-up session (cell/bringup/session.py) as the calibration uses it, its moves included;
- `operator`: what the person at the cell (or the simulated operator) does: place the board, confirm, centre
  the cup on a corner;
- `stations`: the board method's stations, generated and checked (reach, safety along the path, the view);
- `board_method`, `touch_method`: the two ways to measure T_base_cam;
- `report`: the report's lines, files and refusals, and the printable board.
"""
