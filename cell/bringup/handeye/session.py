"""The bring-up session (cell.bringup.Session) as the hand-eye calibration uses it: its own caps on the
arm's acceleration and joint speed, the camera's configured pose (the guess being calibrated) and its lens."""

from __future__ import annotations

from functools import cached_property

import numpy as np

from cell.bringup.session import Session, tool_down

MAX_ACCEL = 1.0  # the calibration's accelerations at most (m/s^2 of tool moves, rad/s^2 of joint moves)
MAX_JOINT_SPEED = 1.0  # rad/s of its joint moves, at most


class HandEyeSession(Session):
    """A Session whose moves (rise, home, go_clear, frame: cell.bringup.session's) run at the calibration's caps."""

    @property
    def accel(self) -> float:
        return min(MAX_ACCEL, self.cfg.safety.max_acceleration)

    @property
    def joint_speed(self) -> float:
        return min(MAX_JOINT_SPEED, self.cfg.safety.max_joint_speed)

    @cached_property
    def T_base_cam(self) -> np.ndarray:
        """camera.T_base_cam as configured: the guess the stations are planned and the touches aimed with."""
        return self.cfg.camera.T_base_cam.matrix()

    @cached_property
    def camera(self):
        """The camera's model (kinematics.CameraModel) from the connected driver's intrinsics."""
        from kinematics import CameraModel

        return CameraModel.from_intrinsics(self.hw.camera.intrinsics)

    def tip(self) -> np.ndarray:
        return self.arm.tcp_pose()[:3, 3]

    def over(self, xy: np.ndarray) -> None:
        """Tool down at travel height over `xy` (rising first, keeping the orientation)."""
        self.rise()
        self.arm.move_to(tool_down(xy[0], xy[1], self.limits.travel_z), self.speed, self.accel)
