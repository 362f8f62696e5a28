"""Kinematics: robot models on Pinocchio (tooltip FK / IK, UR DH calibration), the camera model
(`Intrinsics`: project / deproject), the cup's footprint in the image, the arm's capsules as the camera
sees them, ChArUco boards and hand-eye calibration. Frames and units follow docs/design.md: T_a_b maps points
in b to a, metres."""
from .camera import Intrinsics, contact_to_pixel
from .dh import UR_DH, DHParams, dh_fk
from .handeye import (
    ChessboardSpec,
    HandEyeResidual,
    HandEyeResult,
    calibrate_eye_to_hand,
    estimate_target_pose,
    handeye_residual,
)
from .robot import (
    IKError,
    RobotModel,
    build_robot,
    calibration_deltas,
    format_ur_calibration,
    load_robot,
    read_ur_calibration,
    robot_calibration,
)
from .transforms import (
    invert_transform,
    make_transform,
    matrix_to_rotvec,
    pose_from_xyz_rotvec,
    pose_from_xyz_rpy,
    rotvec_to_matrix,
    transform_points,
)

__all__ = [
    "Intrinsics",
    "ChessboardSpec",
    "DHParams",
    "HandEyeResidual",
    "HandEyeResult",
    "IKError",
    "RobotModel",
    "UR_DH",
    "build_robot",
    "calibrate_eye_to_hand",
    "contact_to_pixel",
    "dh_fk",
    "estimate_target_pose",
    "handeye_residual",
    "invert_transform",
    "load_robot",
    "make_transform",
    "matrix_to_rotvec",
    "pose_from_xyz_rotvec",
    "pose_from_xyz_rpy",
    "read_ur_calibration",
    "calibration_deltas",
    "format_ur_calibration",
    "robot_calibration",
    "rotvec_to_matrix",
    "transform_points",
]
