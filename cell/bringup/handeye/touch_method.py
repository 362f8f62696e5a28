"""`--method touch`: a ChArUco board lying flat in an empty bin. The camera sees its corners with the arm out of
view, then the cup's tip touches 4+ of them: the arm goes above where the current calibration puts each corner,
comes down to hover over it, the operator centres the cup on it, and the arm descends until contact. FK at
contact (plus the cup's compression) gives the corners in the base frame, and cv2.solvePnP of those points
against their pixels gives T_base_cam. No board on the tool."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cell.bringup.handeye.operator import operator_aim, place_board, sim_aim
from cell.errors import UserError

if TYPE_CHECKING:
    from cell.bringup.handeye.session import HandEyeSession

HOVER_M = 0.005  # the cup waits this far above a corner while the operator centres it
TOUCH_PLANE_TOL_M = 0.0015  # a touch further than this from the others' plane is repeated (a false force stop)
BOARD_MOVED_PX = 0.5  # the corners' pixels before and after the touches: further apart means the board moved


def _touch_targets(spec, ids: np.ndarray, n: int) -> np.ndarray:
    """`n` of the detected corner ids spread over the board (farthest-point order from the board's extremes)."""
    pts = spec.corners[ids][:, :2]
    chosen = [int(np.argmin(pts.sum(axis=1)))]
    while len(chosen) < min(n, len(ids)):
        d = np.min(np.linalg.norm(pts[:, None] - pts[chosen][None], axis=2), axis=1)
        chosen.append(int(np.argmax(d)))
    return ids[chosen]


def _corner_pixels(c: HandEyeSession, spec, frames: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Corner ids seen in every one of a few frames and their mean pixels (the arm out of view)."""
    seen = []
    for _ in range(frames):
        ids, px = spec.detect(c.frame().rgb)
        seen.append(dict(zip(ids.tolist(), px)))
    common = sorted(set.intersection(*(set(s) for s in seen)))
    return np.array(common, int), np.array([np.mean([s[i] for s in seen], axis=0) for i in common]).reshape(-1, 2)


def _touch(c: HandEyeSession, xy_expected: np.ndarray, z_expected: float, corner_id: int, aim) -> np.ndarray:
    """One corner touched: over its expected place, down to hover (stopping early on a surface higher than
    expected), centred by the operator, down until contact. Returns the surface point (base) under the tip."""
    from drivers.base import StopReason

    p, comp = c.cfg.policy, c.cfg.gripper.compression
    c.over(xy_expected)
    hover = c.tip()[2] - (z_expected + HOVER_M)
    if hover > 1e-4:
        r = c.arm.descend_until_contact(p.descent_speed, hover, p.force_threshold, None)
        if r.reason != StopReason.TRAVEL_LIMIT:  # touched already: back up to hover over what it met
            T = c.arm.tcp_pose().copy()
            T[2, 3] += HOVER_M + comp
            c.arm.move_to(T, min(c.speed, 0.05), c.accel)
    xy = aim(corner_id, c.tip())
    T = c.arm.tcp_pose().copy()
    if np.linalg.norm(T[:2, 3] - xy) > 1e-5:
        T[:2, 3] = xy
        c.arm.move_to(T, min(c.speed, 0.05), c.accel)
    floor = c.limits.bins["A"].lo[2]  # probe to just under the floor, as the pick loop does
    for b in c.limits.bins.values():
        if b.inside_xy(c.tip()[None])[0]:
            floor = b.lo[2]
    r = c.arm.descend_until_contact(p.descent_speed, c.tip()[2] - floor + comp, p.force_threshold, None)
    if r.reason == StopReason.TRAVEL_LIMIT:
        raise UserError(f"corner {corner_id}: the cup found no surface (the board must lie on the bin's floor)")
    T = c.robot.fk(r.q)
    c.rise()
    return T[:3, 3] - comp * T[:3, 2]  # the cup's compression: the surface is that far up the tool's axis


def floor_board_pose(cfg, spec, bin_name: str, thickness: float = 0.0) -> np.ndarray:
    """T_base_board of a board lying centred on the floor of a bin ("place" or "pick"), printed face up (board z
    down), its x along the bin's x: where the touch method asks for it (the simulated operator puts it there, a
    few mm off). Raised 10 um over its thickness so that the camera's rays meet it before the floor."""
    from cell.safety import bin_box

    bin_cfg = cfg.bins.place if bin_name == "place" else cfg.bins.pick
    box = bin_box(bin_cfg)
    R = bin_cfg.pose.matrix()[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    w, h = spec.size
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([*box.centre[:2], box.lo[2] + thickness + 1e-5]) - R @ [w / 2, h / 2, 0.0]
    return T


def _off_plane(points: dict[int, np.ndarray]) -> tuple[int, float]:
    """The touch furthest from the plane through the others (corner id, signed distance along z, m)."""
    ids = list(points)
    P = np.array([points[i] for i in ids])
    worst, off = ids[0], 0.0
    for k, i in enumerate(ids):
        rest = np.delete(P, k, axis=0)
        A = np.column_stack([rest[:, :2], np.ones(len(rest))])
        coef = np.linalg.lstsq(A, rest[:, 2], rcond=None)[0]
        d = float(P[k, 2] - np.array([*P[k, :2], 1.0]) @ coef)
        if abs(d) > abs(off):
            worst, off = i, d
    return worst, off


def touch_method(args, c: HandEyeSession, spec, out: Path | None) -> dict:
    """Have the board laid in the bin, see its corners, touch some of them and solve: the result's figures
    (report.py prints them), the annotated frame into `out`."""
    from kinematics import invert_transform, transform_points
    from kinematics.charuco import fit_rigid, solve_pnp

    b = c.limits.bins["B" if args.bin == "place" else "A"]
    z_board = float(b.lo[2]) + args.board_thickness
    c.hw.gripper.vacuum_off()
    sim_board = place_board(c, spec, args.yes, T_base_board=floor_board_pose(c.cfg, spec, args.bin, args.board_thickness))
    aim = sim_aim(sim_board, spec, np.random.default_rng(args.seed)) if sim_board is not None else operator_aim(c)
    c.home()
    c.go_clear()
    ids, px = _corner_pixels(c, spec)
    if len(ids) < max(args.touches, 4):
        raise UserError(f"the camera sees {len(ids)} corners of the board in bin {args.bin} (need {max(args.touches, 4)}): "
                        "is it in view, flat, lit, and the board the options describe?")
    # where the current calibration puts each corner: its pixel's ray meeting the board's plane
    rays = transform_points(c.T_base_cam, c.camera.rays(px)) - c.T_base_cam[:3, 3]
    s = (z_board - c.T_base_cam[2, 3]) / rays[:, 2]
    guess = c.T_base_cam[:3, 3] + rays * s[:, None]
    margin = c.limits.cup_radius + 0.005
    reachable = b.inside_xy(guess, margin)
    targets = _touch_targets(spec, ids[reachable], args.touches)
    if len(targets) < 4:
        raise UserError(f"only {len(targets)} corners lie {margin * 1000:.0f} mm inside bin {args.bin}'s walls: centre the board")
    index = {int(i): k for k, i in enumerate(ids)}
    points = {}
    for n, cid in enumerate(targets, 1):
        points[int(cid)] = _touch(c, guess[index[int(cid)], :2], z_board, int(cid), aim)
        print(f"touch {n}/{len(targets)}: corner {cid} at {np.round(points[int(cid)] * 1000, 2).tolist()} mm")
    # The board is flat: a touch off the plane of the others stopped on a false force reading (or slipped):
    # touch it again, worst first.
    for _ in range(len(targets)):
        cid, off = _off_plane(points)
        if abs(off) <= TOUCH_PLANE_TOL_M:
            break
        print(f"corner {cid}: {off * 1000:+.1f} mm off the plane of the other touches; touching it again")
        points[cid] = _touch(c, guess[index[cid], :2], z_board, cid, aim)
    else:
        raise UserError(f"the touches do not lie on one plane (corner {cid} {off * 1000:+.1f} mm off): is the board flat "
                        "and fixed, and the force sensing sound?")
    c.go_clear()
    ids2, px2 = _corner_pixels(c, spec)
    common = [i for i in targets if i in set(ids2.tolist())]
    moved = max((np.linalg.norm(px2[list(ids2).index(i)] - px[index[int(i)]]) for i in common), default=np.inf)
    if moved > BOARD_MOVED_PX:
        raise UserError(f"the board moved during the touches ({moved:.1f} px in the image): fix it down (tape) and run "
                        "it again")
    # The touched corners place the board in the base frame (a rigid fit of its known geometry, which also
    # averages the touches' errors); every corner the camera saw then has a base-frame point, and solvePnP of
    # those points against their pixels gives the camera.
    P = np.array([points[int(i)] for i in targets])
    T_base_board = fit_rigid(spec.corners[targets], P)
    fit = np.linalg.norm(transform_points(T_base_board, spec.corners[targets]) - P, axis=1)
    P_all = transform_points(T_base_board, spec.corners[ids])
    T_cam_base, rms = solve_pnp(P_all, px, c.camera)
    T_base_cam = invert_transform(T_cam_base)
    err = np.linalg.norm(c.camera.project(transform_points(T_cam_base, P_all)) - px, axis=1)
    if out is not None:
        _draw_touches(out, c.frame().rgb, px, T_cam_base, P_all, c.camera)
    return {"T_base_cam": T_base_cam, "touches": len(P), "corners": len(ids), "reprojection_px": rms,
            "reprojection_max_px": float(err.max()),
            "residual_mm": float(np.sqrt(np.mean(fit ** 2)) * 1e3), "residual_max_mm": float(fit.max() * 1e3),
            "residual_deg": None, "residual_max_deg": None,
            "per_touch": [{"corner": int(i), "pixel": [round(float(v), 3) for v in px[index[int(i)]]],
                           "point_mm": [round(float(v * 1e3), 3) for v in p], "off_board_mm": float(d * 1e3)}
                          for i, p, d in zip(targets, P, fit)]}


def _draw_touches(out: Path, rgb, uv, T_cam_base, P, camera) -> None:
    import cv2

    from kinematics import transform_points

    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    for p, q in zip(uv, camera.project(transform_points(T_cam_base, P))):
        cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 4, (0, 200, 0), 1)
        cv2.drawMarker(img, (int(round(q[0])), int(round(q[1]))), (0, 0, 255), cv2.MARKER_CROSS, 6, 1)
    cv2.imwrite(str(out / "touches.png"), img)

