"""Hardware contracts (`drivers.base`; the camera model they carry is `kinematics.camera.Intrinsics`), the
real drivers (RealSense, OAK, UR arm and tool IO), their config sections (`drivers.config`) and the table
of driver kinds every package registers its drivers in (`drivers.registry`). Vendor SDKs are imported
lazily, inside each driver module, so a missing SDK never breaks another driver."""

from drivers.base import (
                          Arm,
                          Camera,
                          CameraTimeout,
                          ContactResult,
                          Disconnected,
                          DriverError,
                          DriverTimeout,
                          EndOfRecording,
                          Frame,
                          Gripper,
                          ProtectiveStop,
                          RecordingError,
                          SafetyViolation,
                          StopReason,
)

__all__ = ["Arm", "Camera", "CameraTimeout", "ContactResult", "Disconnected", "DriverError",
           "DriverTimeout", "EndOfRecording", "Frame", "Gripper", "ProtectiveStop", "RecordingError",
           "SafetyViolation", "StopReason"]
