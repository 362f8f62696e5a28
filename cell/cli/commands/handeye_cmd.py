"""`cell calibrate hand-eye`: where the camera is (`camera.T_base_cam`), measured with the arm and a ChArUco
board (kinematics/charuco.py), and written into the cell's YAML (comments kept, diff shown, asked first).

- `--method board` (the default): a board fixed to the tool, its printed face toward the flange's side so
  the camera sees it while the cup points down, at an offset that need not be known (`--board-offset` is
  only a guess, for planning). The arm visits generated stations around the bins at several heights,
  tilted tens of degrees about x and y with varied yaw, each checked against the workspace and the bins
  (tooltip and board corners, along the whole joint path) and facing the camera; at each, once the arm
  stands still, a frame exposed after it stopped gives the board's pose (cv2.solvePnP on the ChArUco
  corners with the frame's intrinsics). OpenCV's hand-eye solver (cv2.calibrateHandEye, eye-to-hand) starts
  the solve, a least-squares refinement on every corner's reprojection ends it.
- `--method touch`: a board lying flat in an empty bin; the camera sees its corners with the arm out of
  view, then the cup's tip touches 4+ of them: the arm goes above where the current calibration puts each
  corner, comes down to hover over it, the operator centres the cup on it (typed jogs, mm), and the arm
  descends until contact; FK at contact (plus the cup's compression) gives the corners in the base
  frame, and cv2.solvePnP of those points against their pixels gives T_base_cam. No board on the tool.

Either way the command reports the reprojection (px) and the residual (mm, deg), and refuses (exit 1,
nothing written) a solve above the thresholds. On the simulated cell the simulated operator handles the
board: it fixes it by hand (a few mm and about a degree off where asked: sim_cell.SimCamera.attach_board)
and, for touches, centres the cup on each corner to within a human's ~0.3 mm; the board appears in the
frames only while the command runs. docs/calibration.md is the integrator's guide; cell/bringup/handeye/ holds the
parts (stations, the two methods, the report).
"""

from __future__ import annotations

from pathlib import Path

from cell.bringup.handeye.board_method import MIN_STATIONS, board_method
from cell.bringup.handeye.operator import simulated_hand
from cell.bringup.handeye.report import refusals, report_lines, write_board, write_report
from cell.bringup.handeye.touch_method import floor_board_pose, touch_method
from cell.config import load_config, write_config
from cell.errors import UserError

__all__ = ["floor_board_pose", "register"]  # floor_board_pose: where the touch method asks for the board (tests use it)


def _run(args) -> int:
    from cell.bringup.handeye.session import HandEyeSession
    from cell.hardware import build_hardware
    from cell.preflight import check_config
    from kinematics import build_robot
    from kinematics.charuco import CharucoSpec
    from kinematics.handeye import pose_to_xyz_rpy

    if args.stations < MIN_STATIONS or args.touches < 4:
        raise UserError(f"--stations must be at least {MIN_STATIONS} and --touches at least 4", status=2)
    try:
        spec = CharucoSpec(args.squares[0], args.squares[1], args.square, args.marker, args.dictionary)
    except ValueError as exc:
        raise UserError(f"board: {exc}", status=2) from None
    if args.write_board:
        write_board(spec, Path(args.write_board))
        return 0
    if not args.config:
        raise UserError("cell calibrate hand-eye: --config is required (or --write-board PNG to print the board)", status=2)
    cfg = load_config(args.config)
    robot = build_robot(cfg.robot)
    problems = check_config(cfg, robot)
    if problems:
        raise UserError(f"{args.config}: {problems[0]}", status=2)
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    hw = build_hardware(cfg, robot, check_view=False)  # it measures the camera pose the view check needs
    try:
        hw.connect()
        session = HandEyeSession.of(cfg, hw, robot)
        result = (board_method if args.method == "board" else touch_method)(args, session, spec, out)
    finally:
        hand = simulated_hand(hw.camera)  # the simulated operator takes the board away (a person, on a real cell)
        if hand is not None:
            hand.detach_board()
        hw.close()
    refused = refusals(args, result)
    lines = report_lines(args, result, cfg.camera.T_base_cam.matrix(), refused)
    print("\n".join(lines))
    if out is not None:
        write_report(out, args, result, lines)
    if refused:
        raise UserError(f"hand-eye calibration refused, {args.config} not changed: {refused[0]}")
    xyz, rpy = pose_to_xyz_rpy(result["T_base_cam"])
    write_config(args.config, {"camera.T_base_cam": {"xyz": xyz, "rpy": rpy}}, yes=args.yes)
    return 0


def register(cal) -> None:
    p = cal.add_parser("hand-eye", help="camera.T_base_cam from a ChArUco board and the arm, written into the YAML",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--config", help="the cell's YAML (camera.T_base_cam is written back into it)")
    p.add_argument("--write-board", metavar="PNG", help="only write the board (--squares ...) as a PNG to print, and exit")
    p.add_argument("--method", choices=["board", "touch"], default="board",
                   help="board: a board on the tool, seen at many stations; touch: the cup touches the corners of a "
                        "board lying in a bin")
    p.add_argument("--yes", action="store_true", help="no questions: the board is in place, write the result")
    p.add_argument("--out", metavar="DIR", help="a report folder: report.md, result.json and annotated frames")
    b = p.add_argument_group("the board")
    b.add_argument("--squares", type=int, nargs=2, default=(7, 5), metavar=("X", "Y"), help="squares across and down (7 5)")
    b.add_argument("--square", type=float, default=0.04, help="square side (m, 0.04)")
    b.add_argument("--marker", type=float, default=0.03, help="ArUco marker side (m, 0.03)")
    b.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary (DICT_4X4_50)")
    b.add_argument("--board-offset", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="board method: roughly where the board's centre is from the cup's tip, in the tool frame (m; "
                        "for planning the stations only, the solve finds the true offset). Default: 0.14 m from the "
                        "tip, level with it, away from the robot's base with the arm at arm.home_q")
    b.add_argument("--board-thickness", type=float, default=0.0, help="touch method: the board's thickness (m, 0)")
    s = p.add_argument_group("the solve")
    s.add_argument("--stations", type=int, default=15, help=f"board method: stations to visit (15; at least {MIN_STATIONS})")
    s.add_argument("--solver", default="park", choices=["park", "tsai", "horaud", "andreff", "daniilidis"],
                   help="OpenCV's hand-eye solver that starts the refinement (park)")
    s.add_argument("--touches", type=int, default=6, help="touch method: corners to touch (6; at least 4)")
    s.add_argument("--bin", choices=["place", "pick"], default="place", help="touch method: the bin the board lies in")
    s.add_argument("--seed", type=int, default=0, help="seed of the station generator")
    s.add_argument("--max-residual-mm", type=float, default=2.0, help="refuse above this residual (mm, 2)")
    s.add_argument("--max-residual-deg", type=float, default=0.5, help="board method: refuse above this rotation residual (deg, 0.5)")
    s.add_argument("--max-reprojection-px", type=float, default=1.0, help="refuse above this reprojection rms (px, 1)")
    p.set_defaults(func=_run)
