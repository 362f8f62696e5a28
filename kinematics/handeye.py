"""Eye-to-hand calibration: a fixed overhead camera looks at a target held by the arm.

Unknowns are T_base_cam (what we want) and T_tool_target (how the target sits in the
gripper). For each station i the chain base <- tool <- target <- cam closes:
    T_base_tool_i @ T_tool_target = T_base_cam @ T_cam_target_i.
OpenCV's calibrateHandEye solves the eye-in-hand form; as its documentation says, feeding
it base->gripper (the inverses of T_base_tool_i) instead of gripper->base turns it into the
eye-to-hand solver, and its "cam2gripper" output is then cam2base = T_base_cam.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics
from .transforms import invert_transform, make_transform, matrix_to_rotvec

_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")


@dataclass
class HandEyeResidual:
    """How well the stations agree once calibrated (0 for perfect data)."""

    translation_rms_m: float
    translation_max_m: float
    rotation_rms_rad: float
    rotation_max_rad: float
    per_station_m: np.ndarray  # translation deviation of each station's T_tool_target
    per_station_rad: np.ndarray

    def __str__(self) -> str:
        return (
            f"hand-eye residual over {len(self.per_station_m)} stations: "
            f"translation rms {self.translation_rms_m * 1e3:.3f} mm (max {self.translation_max_m * 1e3:.3f} mm), "
            f"rotation rms {np.degrees(self.rotation_rms_rad):.3f} deg "
            f"(max {np.degrees(self.rotation_max_rad):.3f} deg)"
        )


@dataclass
class HandEyeResult:
    T_base_cam: np.ndarray
    T_tool_target: np.ndarray
    residual: HandEyeResidual
    method: str


def _mean_rotation(Rs: Sequence[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean: the rotation closest (Frobenius) to the arithmetic mean."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def handeye_residual(T_base_tool_list, T_cam_target_list, T_base_cam) -> tuple[np.ndarray, HandEyeResidual]:
    """Spread of T_tool_target implied by each station under T_base_cam; returns (mean, residual)."""
    implied = [
        invert_transform(Tbt) @ T_base_cam @ Tct for Tbt, Tct in zip(T_base_tool_list, T_cam_target_list)
    ]
    R_mean = _mean_rotation([T[:3, :3] for T in implied])
    t_mean = np.mean([T[:3, 3] for T in implied], axis=0)
    dt = np.array([np.linalg.norm(T[:3, 3] - t_mean) for T in implied])
    dr = np.array([np.linalg.norm(matrix_to_rotvec(R_mean.T @ T[:3, :3])) for T in implied])
    res = HandEyeResidual(
        translation_rms_m=float(np.sqrt(np.mean(dt**2))),
        translation_max_m=float(dt.max()),
        rotation_rms_rad=float(np.sqrt(np.mean(dr**2))),
        rotation_max_rad=float(dr.max()),
        per_station_m=dt,
        per_station_rad=dr,
    )
    return make_transform(R_mean, t_mean), res


def calibrate_eye_to_hand(
    T_base_tool_list: Sequence[np.ndarray],
    T_cam_target_list: Sequence[np.ndarray],
    method: str = "park",
) -> HandEyeResult:
    """T_base_cam from >= 3 stations (arm pose from FK, target pose seen by the camera).

    Stations need rotations about at least two non-parallel axes, or the problem is
    degenerate. `result.residual` says how consistent the data are.
    """
    import cv2

    if len(T_base_tool_list) != len(T_cam_target_list):
        raise ValueError("need one camera observation per arm pose")
    if len(T_base_tool_list) < 3:
        raise ValueError("eye-to-hand calibration needs at least 3 stations")
    if method.lower() not in _METHODS:
        raise ValueError(f"unknown hand-eye method {method!r}; expected one of {_METHODS}")
    flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
    T_tool_base = [invert_transform(T) for T in T_base_tool_list]
    R_cam2base, t_cam2base = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_tool_base],
        [T[:3, 3].reshape(3, 1) for T in T_tool_base],
        [np.asarray(T, dtype=float)[:3, :3] for T in T_cam_target_list],
        [np.asarray(T, dtype=float)[:3, 3].reshape(3, 1) for T in T_cam_target_list],
        method=flag,
    )
    T_base_cam = make_transform(R_cam2base, t_cam2base.ravel())
    T_tool_target, residual = handeye_residual(T_base_tool_list, T_cam_target_list, T_base_cam)
    return HandEyeResult(T_base_cam, T_tool_target, residual, method.lower())


@dataclass
class RefinedHandEye:
    """The eye-to-hand chain refined on every corner of every station: reprojection (px) of the corners
    through base <- tool <- target, seen from T_base_cam."""

    T_base_cam: np.ndarray
    T_tool_target: np.ndarray
    reprojection_rms_px: float
    reprojection_max_px: float
    per_station_px: np.ndarray  # rms of each station


def _chain_pixels(T_base_cam, T_tool_target, T_base_tool_list, object_points, camera: Intrinsics) -> list[np.ndarray]:
    T_cam_base = invert_transform(T_base_cam)
    out = []
    for Tbt, obj in zip(T_base_tool_list, object_points):
        T = T_cam_base @ Tbt @ T_tool_target
        out.append(camera.project(np.asarray(obj, float) @ T[:3, :3].T + T[:3, 3]))
    return out


def _perturbed(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    """T moved by a small twist x = (rotation vector, translation), applied in T's own frame."""
    from .transforms import rotvec_to_matrix
    return T @ make_transform(rotvec_to_matrix(x[:3]), x[3:])


def refine_eye_to_hand(T_base_tool_list: Sequence[np.ndarray], object_points: Sequence[np.ndarray],
                       pixels: Sequence[np.ndarray], camera: Intrinsics, T_base_cam: np.ndarray,
                       T_tool_target: np.ndarray) -> RefinedHandEye:
    """Both unknowns of the eye-to-hand chain refined together by least squares on the pixel reprojection of
    every detected corner (object_points[i]: (N_i, 3) in the target frame, pixels[i]: (N_i, 2) where station
    i saw them), from a closed-form start (calibrate_eye_to_hand). The closed-form solvers weigh each
    station's PnP pose, whose depth is its weakest part; the reprojection weighs what the camera measured."""
    from scipy.optimize import least_squares

    px = [np.asarray(p, float).reshape(-1, 2) for p in pixels]

    def residuals(x):
        pred = _chain_pixels(_perturbed(T_base_cam, x[:6]), _perturbed(T_tool_target, x[6:]), T_base_tool_list,
                             object_points, camera)
        return np.concatenate([(a - b).ravel() for a, b in zip(pred, px)])

    # soft_l1 with a 1 px scale: a corner detected a pixel off (glare, an edge of the arm) cannot pull the solve
    sol = least_squares(residuals, np.zeros(12), loss="soft_l1", f_scale=1.0, x_scale=0.01, method="trf")
    Tc, Tt = _perturbed(T_base_cam, sol.x[:6]), _perturbed(T_tool_target, sol.x[6:])
    err = [np.linalg.norm(a - b, axis=1) for a, b in zip(_chain_pixels(Tc, Tt, T_base_tool_list, object_points, camera), px)]
    allerr = np.concatenate(err)
    return RefinedHandEye(Tc, Tt, float(np.sqrt(np.mean(allerr**2))), float(allerr.max()),
                          np.array([np.sqrt(np.mean(e**2)) for e in err]))


def pose_to_xyz_rpy(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(xyz, rpy) of a transform in the config's Pose convention (settings.base.Pose: R = Rz(yaw) Ry(pitch)
    Rx(roll)); rpy in (-pi, pi]."""
    R = np.asarray(T, float)[:3, :3]
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(R[2, 0]) < 1.0 - 1e-9:
        roll, yaw = float(np.arctan2(R[2, 1], R[2, 2])), float(np.arctan2(R[1, 0], R[0, 0]))
    else:  # gimbal lock (pitch +-90 deg): roll and yaw share one axis; put it all in yaw
        roll, yaw = 0.0, float(np.arctan2(-R[0, 1], R[1, 1]))
    return [float(v) for v in np.asarray(T, float)[:3, 3]], [roll, pitch, yaw]


@dataclass(frozen=True)
class ChessboardSpec:
    """Inner-corner grid (cols x rows) and square size (m). Use one odd and one even count so
    the board's orientation is unambiguous. Target frame (OpenCV's): origin at the first
    detected corner, x along a row of corners, y from row to row, z = x cross y."""

    cols: int
    rows: int
    square: float

    def object_points(self) -> np.ndarray:
        j, i = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        return np.stack([j.ravel(), i.ravel(), np.zeros(j.size)], axis=1) * self.square


def estimate_target_pose(image: np.ndarray, board_spec: ChessboardSpec, camera: Intrinsics) -> np.ndarray | None:
    """T_cam_target of a chessboard in an image (gray or BGR/RGB), or None if not found."""
    import cv2

    img = np.asarray(image)
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if gray.dtype != np.uint8:
        gray = cv2.normalize(gray, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    size = (board_spec.cols, board_spec.rows)
    found, corners = cv2.findChessboardCorners(gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria).reshape(-1, 2)
    # Undistort with our own model (covers librealsense's inverse model too), then solve
    # PnP on the ideal normalised plane: K = I, no distortion.
    ideal = np.ascontiguousarray(camera.rays(corners)[:, :2])
    obj = board_spec.object_points()
    ok, rvec, tvec = cv2.solvePnP(obj, ideal, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, ideal, np.eye(3), None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return make_transform(R, tvec.ravel())
