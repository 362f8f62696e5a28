"""Hardware contracts and the real drivers. Vendor SDKs are imported lazily, inside each driver module,
so a missing SDK never breaks another driver."""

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
