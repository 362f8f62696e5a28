"""The board method's stations: where the arm holds the tool-fixed board for the camera. Generated around the
bins at several heights, tilted about base x and y with varied yaw, each reachable, safe along its joint path
(the tooltip and the board's corners inside the safety rules, the wrist clear of the camera), and with the
board in view and facing the camera by the current guess of camera.T_base_cam."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from cell.bringup.handeye.session import HandEyeSession

DEFAULT_OFFSET_M = 0.14  # the board's centre from the cup's tip: clear of the cup (a 24 x 20 cm board's half width)
FACING_DEG = 55.0  # most angle between the board's face normal and the direction to the camera
CAMERA_CLEARANCE_M = 0.15  # the arm stays this far from the camera (its pose guessed to a few cm)
IMAGE_MARGIN = 0.05  # board corners at least this fraction of the image size inside its edges (guess errors)


@dataclass
class Station:
    q: np.ndarray
    T_base_tool: np.ndarray


def default_offset(c: HandEyeSession) -> np.ndarray:
    """The board's centre in the tool frame when --board-offset is not given: DEFAULT_OFFSET_M from the tip, level
    with it, on the side away from the robot's base with the arm at arm.home_q (not under the arm's wrist)."""
    T = c.robot.fk(np.asarray(c.cfg.arm.home_q, float))
    radial = np.array([T[0, 3], T[1, 3], 0.0])
    radial = radial / np.linalg.norm(radial) if np.linalg.norm(radial) > 1e-6 else np.array([1.0, 0.0, 0.0])
    return T[:3, :3].T @ (DEFAULT_OFFSET_M * radial)


def nominal_board(spec, offset) -> np.ndarray:
    """T_tool_board of the planning guess: the board's centre at `offset` (tool frame), its axes the tool's,
    printed face toward the flange (looking along -tool z: up while the cup points down)."""
    from kinematics import make_transform

    w, h = spec.size
    return make_transform(np.eye(3), np.asarray(offset, float) - [w / 2, h / 2, 0.0])


def _outline(spec) -> np.ndarray:
    """The board's four outer corners and centre (board frame)."""
    w, h = spec.size
    return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0], [w / 2, h / 2, 0]], float)


def _board_ok(T_base_board: np.ndarray, spec, c: HandEyeSession) -> bool:
    """The board at this pose is in the camera's view (by the current guess, with a margin for its error)
    and faces the camera."""
    from kinematics import invert_transform, transform_points

    pts = transform_points(T_base_board, _outline(spec))
    to_cam = c.T_base_cam[:3, 3] - pts[4]
    facing = -T_base_board[:3, 2] @ to_cam / np.linalg.norm(to_cam)
    if facing < np.cos(np.radians(FACING_DEG)):
        return False
    pc = transform_points(invert_transform(c.T_base_cam), pts[:4])
    if np.any(pc[:, 2] <= 0):
        return False
    uv = c.camera.project(pc)
    m = IMAGE_MARGIN * np.array([c.camera.width, c.camera.height])
    return bool(np.all((uv >= m) & (uv <= np.array([c.camera.width - 1, c.camera.height - 1]) - m)))


def _camera_gap(robot, q: np.ndarray, camera_xyz: np.ndarray) -> float:
    """Distance (m) from the camera to the surface of the arm's capsule proxies at q."""
    from kinematics.arm_view import arm_capsules

    gap = np.inf
    for a, b, r in arm_capsules(robot, q):
        t = np.clip((camera_xyz - a) @ (b - a) / max((b - a) @ (b - a), 1e-12), 0.0, 1.0)
        gap = min(gap, float(np.linalg.norm(camera_xyz - (a + t * (b - a)))) - r)
    return gap


def _path_safe(q0: np.ndarray, q1: np.ndarray, T_tool_board: np.ndarray, spec, c: HandEyeSession) -> bool:
    """The joint move q0 -> q1 keeps the tooltip and the board's corners inside the safety rules (workspace,
    nothing below the bins' rims outside a bin), at the points SafeArm.move_joints checks, and the arm's
    wrist CAMERA_CLEARANCE_M from the camera (a tilted, raised tool brings it up towards the camera)."""
    from cell.safety import SafetyViolation
    from kinematics import transform_points

    corners = _outline(spec)[:4]
    try:
        for t in np.linspace(0.0, 1.0, 21):
            q = q0 + t * (q1 - q0)
            T = c.robot.fk(q)
            c.limits.check_points(np.vstack([T[:3, 3], transform_points(T @ T_tool_board, corners)]), "station")
            if _camera_gap(c.robot, q, c.T_base_cam[:3, 3]) < CAMERA_CLEARANCE_M:
                return False
    except SafetyViolation:
        return False
    return True


def _ik(robot, T: np.ndarray, seeds) -> np.ndarray | None:
    """The IK solution nearest the first seed that converges within the joint limits."""
    from kinematics import IKError

    best = None
    for s in seeds:
        try:
            q = robot.ik(T, s)
        except IKError:
            continue
        if robot.within_limits(q) and (best is None or np.abs(q - seeds[0]).max() < np.abs(best - seeds[0]).max()):
            best = q
    return best


def board_stations(c: HandEyeSession, spec, offset, n: int, seed: int = 0, tries: int = 60) -> list[Station]:
    """`n` stations for the tool-held board: board centres spread over the image at three heights above the
    bins, the tool tilted 12-35 deg about base x and y (the signs cycling, so rotations span both axes) and
    turned so that the board sits on the far side of the tool from the robot's base (the arm behind it), each
    reachable (IK within the joint limits, near the previous station's joints), safe along the joint path
    from the previous one, in view and facing the camera."""
    from cell.loop import TOOL_DOWN
    from kinematics import make_transform
    from kinematics.transforms import rpy_to_matrix

    rng = np.random.default_rng(seed)
    lim, cam = c.limits, c.camera
    T_tool_board = nominal_board(spec, offset)
    centre_tool = np.asarray(offset, float)
    phi0 = np.arctan2(*(TOOL_DOWN @ centre_tool)[1::-1]) if np.linalg.norm(centre_tool[:2]) > 1e-3 else 0.0
    z_lo = lim.travel_z + 0.05
    z_hi = min(lim.workspace.hi[2] - 0.05, z_lo + 0.2)
    heights = np.linspace(z_lo, max(z_lo, z_hi), 3)
    signs = [(1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (0, 1), (-1, 0), (0, -1)]
    home = q_prev = np.asarray(c.cfg.arm.home_q, float)
    out: list[Station] = []
    for _ in range(n * tries):
        if len(out) == n:
            break
        i = len(out)
        sx, sy = signs[i % len(signs)]
        a, b = (s * np.radians(rng.uniform(12, 35)) if s else np.radians(rng.uniform(-5, 5)) for s in (sx, sy))
        zc = heights[i % len(heights)]
        # the board's centre: a pixel in the middle 60% of the image, where its ray meets the height zc
        uv = rng.uniform(0.2, 0.8, 2) * [cam.width - 1, cam.height - 1]
        ray = c.T_base_cam[:3, :3] @ cam.rays(uv[None])[0]
        if abs(ray[2]) < 1e-6:
            continue
        centre = c.T_base_cam[:3, 3] + ray * (zc - c.T_base_cam[2, 3]) / ray[2]
        yaw = np.arctan2(centre[1], centre[0]) + np.radians(rng.uniform(-50, 50)) - phi0
        R = rpy_to_matrix([a, b, yaw]) @ TOOL_DOWN
        T = make_transform(R, centre - R @ centre_tool)
        if not _board_ok(T @ T_tool_board, spec, c):
            continue
        seeds = [q_prev] + [q_prev + d * np.eye(6)[5] for d in (np.pi, -np.pi)]
        q = _ik(c.robot, T, seeds)
        if q is None or not _path_safe(q_prev, q, T_tool_board, spec, c) or not _path_safe(q, home, T_tool_board, spec, c):
            continue
        out.append(Station(q, c.robot.fk(q)))
        q_prev = q
    return out

