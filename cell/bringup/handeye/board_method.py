"""`--method board`: a ChArUco board fixed to the tool, seen by the camera at generated stations (stations.py).
At each, once the arm stands still, a frame exposed after it stopped gives the board's pose (cv2.solvePnP on
the ChArUco corners); OpenCV's eye-to-hand solver (cv2.calibrateHandEye) starts the solve, a least-squares
refinement on every corner's reprojection ends it (kinematics/handeye.py)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cell.bringup.handeye.operator import can_confirm, place_board, simulated_hand
from cell.bringup.handeye.stations import board_stations, default_offset, nominal_board
from cell.errors import UserError

if TYPE_CHECKING:
    from cell.bringup.handeye.session import HandEyeSession

MIN_STATIONS = 6  # board views a solve needs: rotations about several axes
MIN_CORNERS = 8  # corners a board view needs to count


@dataclass
class View:
    """The board seen at one station: where the tool was (FK of the joints there) and the board's detection."""

    station: int
    T_base_tool: np.ndarray
    board: object  # kinematics.charuco.BoardView
    frame: object = field(repr=False)


def board_method(args, c: HandEyeSession, spec, out: Path | None) -> dict:
    """Plan the stations, have the board fixed to the tool, view it at each station and solve: the result's
    figures (report.py prints them), annotated frames into `out`."""
    from kinematics.charuco import board_view
    from kinematics.handeye import calibrate_eye_to_hand, handeye_residual, refine_eye_to_hand

    offset = np.asarray(args.board_offset, float) if args.board_offset is not None else default_offset(c)
    stations = board_stations(c, spec, offset, args.stations, seed=args.seed)
    if len(stations) < MIN_STATIONS:
        raise UserError(f"only {len(stations)} safe stations found where the camera would see the board (need "
                        f"{MIN_STATIONS}): check --board-offset, the workspace and camera.T_base_cam", status=2)
    can_confirm(args.yes)
    c.home()  # the board goes on with the arm at home: every station's path from there and back is checked
    place_board(c, spec, args.yes, T_tool_board=nominal_board(spec, offset))
    views: list[View] = []
    for i, st in enumerate(stations, 1):
        c.arm.move_joints(st.q, c.joint_speed, c.accel)
        f = c.frame()
        T_base_tool = c.robot.fk(c.arm.joint_positions())  # where the arm is, not where it was sent
        v = board_view(spec, f.rgb, c.camera, MIN_CORNERS)
        if v is None:
            print(f"station {i}/{len(stations)}: board not seen (fewer than {MIN_CORNERS} corners)")
            continue
        print(f"station {i}/{len(stations)}: {len(v.ids)} corners, PnP reprojection {v.reprojection_px:.3f} px")
        views.append(View(i, T_base_tool, v, f))
    c.arm.move_joints(np.asarray(c.cfg.arm.home_q, float), c.joint_speed, c.accel)
    if simulated_hand(c.hw.camera) is None:
        print("done with the board: take it off the tool (the arm waits at home)")
    if len(views) < MIN_STATIONS:
        raise UserError(f"the board was seen at {len(views)} of {len(stations)} stations (need {MIN_STATIONS}): check "
                        "that it faces the camera, is lit and is the board given by --squares/--square/--marker")
    Tbt = [v.T_base_tool for v in views]
    Tct = [v.board.T_cam_board for v in views]
    first = calibrate_eye_to_hand(Tbt, Tct, method=args.solver)
    ref = refine_eye_to_hand(Tbt, [v.board.object_points for v in views], [v.board.pixels for v in views], c.camera,
                             first.T_base_cam, first.T_tool_target)
    _, res = handeye_residual(Tbt, Tct, ref.T_base_cam)
    if out is not None:
        _draw_views(out, views, ref, c.camera)
    return {"T_base_cam": ref.T_base_cam, "T_tool_board": ref.T_tool_target, "views": len(views),
            "stations": len(stations), "corners": int(sum(len(v.board.ids) for v in views)),
            "pnp_reprojection_px": float(np.sqrt(np.mean([v.board.reprojection_px ** 2 for v in views]))),
            "reprojection_px": ref.reprojection_rms_px, "reprojection_max_px": ref.reprojection_max_px,
            "residual_mm": res.translation_rms_m * 1e3, "residual_max_mm": res.translation_max_m * 1e3,
            "residual_deg": float(np.degrees(res.rotation_rms_rad)),
            "residual_max_deg": float(np.degrees(res.rotation_max_rad)),
            "per_station": [{"station": v.station, "corners": len(v.board.ids), "pnp_px": v.board.reprojection_px,
                             "chain_px": float(p), "residual_mm": float(m * 1e3), "residual_deg": float(np.degrees(r))}
                            for v, p, m, r in zip(views, ref.per_station_px, res.per_station_m, res.per_station_rad)]}


def _draw_views(out: Path, views: list[View], ref, camera) -> None:
    """Each station's frame with the detected corners (green) and the solved chain's reprojection (red)."""
    import cv2

    from kinematics import invert_transform, transform_points

    for v in views:
        img = cv2.cvtColor(v.frame.rgb, cv2.COLOR_RGB2BGR)
        T = invert_transform(ref.T_base_cam) @ v.T_base_tool @ ref.T_tool_target
        pred = camera.project(transform_points(T, v.board.object_points))
        for p in v.board.pixels:
            cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 3, (0, 200, 0), 1)
        for p in pred:
            cv2.drawMarker(img, (int(round(p[0])), int(round(p[1]))), (0, 0, 255), cv2.MARKER_CROSS, 5, 1)
        cv2.imwrite(str(out / f"station_{v.station:02d}.png"), img)

