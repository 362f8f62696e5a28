"""Eye-to-hand calibration on synthetic stations, and chessboard pose from a rendered image."""
import numpy as np
import pytest

from kinematics import (
    ChessboardSpec,
    Intrinsics,
    calibrate_eye_to_hand,
    estimate_target_pose,
    invert_transform,
    load_robot,
    matrix_to_rotvec,
    pose_from_xyz_rotvec,
    pose_from_xyz_rpy,
)

# Overhead camera 1.3 m up, tilted a little, looking down at the cell.
T_BASE_CAM = pose_from_xyz_rpy([0.45, -0.1, 1.3], [np.pi - 0.12, 0.08, 0.6])
# The board sits 5 cm beyond the flange, rotated in the gripper.
T_TOOL_TARGET = pose_from_xyz_rotvec([0.02, -0.01, 0.05], [0.1, -0.2, 0.7])


def stations(n, rng, noise_m=0.0, noise_rad=0.0):
    """Arm poses from real FK (UR5e) around a point under the camera, board facing up."""
    robot = load_robot("ur5e")
    home = np.array([0.0, -1.6, 1.6, -1.6, -1.57, 0.0])
    T_base_tool, T_cam_target = [], []
    for _ in range(n):
        q = home + rng.uniform(-0.35, 0.35, 6) * [0.6, 0.5, 0.5, 1.0, 1.0, 2.0]
        Tbt = robot.fk(q)
        Tct = invert_transform(T_BASE_CAM) @ Tbt @ T_TOOL_TARGET
        if noise_m or noise_rad:
            Tct = Tct @ pose_from_xyz_rotvec(rng.normal(0, noise_m, 3), rng.normal(0, noise_rad, 3))
        T_base_tool.append(Tbt)
        T_cam_target.append(Tct)
    return T_base_tool, T_cam_target


def rot_err(A, B):
    return float(np.linalg.norm(matrix_to_rotvec(A[:3, :3].T @ B[:3, :3])))


@pytest.mark.parametrize("method", ["park", "tsai", "horaud", "andreff", "daniilidis"])
def test_noiseless_recovers_T_base_cam(method):
    Tbt, Tct = stations(12, np.random.default_rng(1))
    res = calibrate_eye_to_hand(Tbt, Tct, method=method)
    assert np.linalg.norm(res.T_base_cam[:3, 3] - T_BASE_CAM[:3, 3]) < 1e-6
    assert rot_err(res.T_base_cam, T_BASE_CAM) < 1e-6
    assert np.linalg.norm(res.T_tool_target[:3, 3] - T_TOOL_TARGET[:3, 3]) < 1e-6
    assert res.residual.translation_max_m < 1e-6 and res.residual.rotation_max_rad < 1e-6
    assert res.method == method


def test_noisy_stations_report_a_residual():
    Tbt, Tct = stations(25, np.random.default_rng(2), noise_m=0.5e-3, noise_rad=1e-3)
    res = calibrate_eye_to_hand(Tbt, Tct)
    assert np.linalg.norm(res.T_base_cam[:3, 3] - T_BASE_CAM[:3, 3]) < 5e-3
    assert rot_err(res.T_base_cam, T_BASE_CAM) < 5e-3
    # The residual sees the noise (sub-mm / mrad scale) but not much more.
    assert 1e-4 < res.residual.translation_rms_m < 5e-3
    assert 1e-4 < res.residual.rotation_rms_rad < 1e-2
    assert "mm" in str(res.residual)


def test_wrong_calibration_has_large_residual():
    from kinematics import handeye_residual

    Tbt, Tct = stations(10, np.random.default_rng(3))
    wrong = T_BASE_CAM @ pose_from_xyz_rotvec([0.02, 0, 0], [0, 0, 0.05])
    _, res = handeye_residual(Tbt, Tct, wrong)
    assert res.translation_max_m > 1e-3


def test_input_validation():
    Tbt, Tct = stations(5, np.random.default_rng(4))
    with pytest.raises(ValueError):
        calibrate_eye_to_hand(Tbt[:2], Tct[:2])
    with pytest.raises(ValueError):
        calibrate_eye_to_hand(Tbt, Tct[:4])
    with pytest.raises(ValueError):
        calibrate_eye_to_hand(Tbt, Tct, method="magic")


def render_chessboard(cam: Intrinsics, spec: ChessboardSpec, T_cam_target, ss=2):
    """Ray-cast a chessboard (white margin of one square) through the camera model, with
    ss x ss supersampling so corners land with sub-pixel accuracy."""
    h, w = cam.height, cam.width
    off = (np.arange(ss) + 0.5) / ss - 0.5
    v, u = np.mgrid[0:h, 0:w].astype(float)
    shape = (h, w, ss, ss)
    uu = np.broadcast_to(u[..., None, None] + off[None, None, None, :], shape).ravel()
    vv = np.broadcast_to(v[..., None, None] + off[None, None, :, None], shape).ravel()
    rays = cam.rays(np.column_stack([uu, vv]))
    R, t = T_cam_target[:3, :3], T_cam_target[:3, 3]
    o = -R.T @ t  # camera centre in target coordinates
    d = rays @ R  # ray directions in target coordinates (R^T r, row-wise)
    s = -o[2] / d[:, 2]
    X = o[:2] + s[:, None] * d[:, :2]
    ij = np.floor(X / spec.square).astype(int) + 1  # squares start one square before corner 0
    inside = (ij[:, 0] >= 0) & (ij[:, 0] <= spec.cols) & (ij[:, 1] >= 0) & (ij[:, 1] <= spec.rows) & (s > 0)
    black = inside & ((ij[:, 0] + ij[:, 1]) % 2 == 0)
    img = np.where(black, 20.0, 235.0).reshape(h, w, ss * ss).mean(axis=2)
    return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)


@pytest.mark.parametrize("coeffs", [(0.0,) * 5, (-0.12, 0.03, 5e-4, -3e-4, 0.0)])
def test_estimate_target_pose_from_rendered_board(coeffs):
    cam = Intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0, coeffs=coeffs)
    spec = ChessboardSpec(cols=7, rows=6, square=0.03)
    T_cam_target = pose_from_xyz_rpy([-0.09, -0.07, 0.6], [0.25, -0.2, 0.1])
    img = render_chessboard(cam, spec, T_cam_target)
    est = estimate_target_pose(img, spec, cam)
    assert est is not None
    assert np.linalg.norm(est[:3, 3] - T_cam_target[:3, 3]) < 1e-3  # ~0.1 mm seen
    assert rot_err(est, T_cam_target) < np.radians(0.25)  # ~0.07 deg seen


def test_estimate_target_pose_none_without_board():
    cam = Intrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)
    assert estimate_target_pose(np.full((240, 320), 128, np.uint8), ChessboardSpec(7, 6, 0.03), cam) is None
