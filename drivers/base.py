"""Hardware contracts: the only view of the hardware the cell loop has.

Every real, simulated and replayed driver implements one of `Camera`, `Arm` or `Gripper`, returns the
dataclasses below and raises the errors below, so the loop can react the same way whatever is behind
it. SI units throughout: metres, seconds, newtons, radians. Poses are 4x4 homogeneous matrices
`T_base_tool` in the robot's base frame (the frame the controller reports TCP poses in).
"""

from __future__ import annotations

import abc
import enum
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.path import Waypoint
from kinematics.camera import Intrinsics  # the one camera model: kinematics owns it, frames carry it


# --------------------------------------------------------------------------------------------- errors
class DriverError(RuntimeError):
    """Base of every hardware error; the loop catches this to keep stored records safe."""


class DriverTimeout(DriverError, TimeoutError):
    """A device did not answer in time (no frame, no reply from the controller)."""


class CameraTimeout(DriverTimeout):
    """`Camera.read()` got no frame within its timeout."""


class Disconnected(DriverError, ConnectionError):
    """The device is gone (unplugged, network down, controller rebooted)."""


class ArmUnreachable(Disconnected):
    """The arm's controller does not answer (network down, cable pulled): no command can arrive, so none is
    sent; the controller's own bounds (its watchdog, the motion's travel limit) hold the arm."""


class ProtectiveStop(DriverError):
    """The arm is in protective (or emergency) stop; motion is refused until `recover()`."""


class ProgramStopped(DriverError):
    """The controller ended the motion program by itself mid-motion (its watchdog saw this host fall silent
    for longer than it allows, a stalled host). The arm has stopped; the next motion starts the program
    again. The motion's result, if any, is lost."""


class StoppedOnController(DriverError):
    """The motion program was stopped or paused on the controller by something other than this host's own
    silence (a person's Stop or Pause on the teach pendant, the dashboard, another client): the host does not
    restart it, a person decides (`cell resume`, which calls `recover()`). The arm stays where it stopped."""


class SafetyViolation(DriverError):
    """A command was refused because it leaves the workspace or exceeds a speed limit."""


class VacuumFault(DriverError):
    """The vacuum reads a seal where there can be none (the cup in free air: an item stuck on it, a switch
    stuck high) or will not let go at the place bin: the cell must pause for a person, never label it."""


class ItemHeld(DriverError):
    """An item is held on the cup, the vacuum on, and the arm cannot take it over a bin to let go of it (a driver
    error, a protective stop): switching the vacuum off would drop it wherever the arm is. A person decides."""


class RecordingError(DriverError):
    """A recording to replay is missing, corrupt or of the wrong kind."""


class EndOfRecording(RecordingError):
    """A recording (or replayed store) has played to its end and is not set to loop."""


class RecordingDamaged(RecordingError):
    """A recording is truncated or otherwise damaged: it cannot be played to its end (never reported as
    an `EndOfRecording`, which means the recording is complete)."""


# ------------------------------------------------------------------------------------------ dataclasses
@dataclass
class Frame:
    """One capture: RGB and depth aligned to RGB (same pixel grid, same intrinsics)."""

    rgb: np.ndarray  # H x W x 3 uint8
    depth: np.ndarray  # H x W float32 metres along the optical axis; NaN where the sensor has no return
    intrinsics: Intrinsics
    serial: str
    # Seconds, the moment of exposure, on the clock its camera's `clock()` reads: the loop takes only a frame
    # stamped after the arm came to rest (`clock()` read then). Live cameras stamp on the host's wall clock
    # (time.time(): librealsense's global and system time domains; the UR emulator's frame server), the
    # simulated cell on its world's simulated time, the OAK on depthai's host-synced steady clock. Recorded
    # frames (replay, RealSense playback) keep their recorded stamps and their camera's clock() is None.
    timestamp: float
    frame_number: int
    # Simulators fill this (e.g. "depth": true depth, "segmentation": item ids); real drivers leave it empty.
    ground_truth: dict[str, Any] = field(default_factory=dict)
    # The clock `timestamp` is on, for the record (after ground_truth, which callers pass by position):
    # librealsense's timestamp domain ("global_time", "system_time"; "hardware_clock" in recordings),
    # "time_of_arrival" (a live RealSense that stamps on its own clock only: the host's arrival time instead),
    # "host_steady" (the OAK: depthai's host-synced steady clock); "" where the camera does not say.
    timestamp_domain: str = ""

    def __post_init__(self) -> None:
        h, w = self.depth.shape[:2]
        if self.rgb.shape != (h, w, 3) or self.rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be {h}x{w}x3 uint8 to match depth, got {self.rgb.shape} {self.rgb.dtype}")
        if self.depth.dtype != np.float32:
            raise ValueError(f"depth must be float32 metres, got {self.depth.dtype}")
        if (w, h) != (self.intrinsics.width, self.intrinsics.height):
            raise ValueError(f"intrinsics are {self.intrinsics.width}x{self.intrinsics.height}, frame is {w}x{h}")


class StopReason(str, enum.Enum):
    """Why a descent stopped."""

    VACUUM_SEAL = "vacuum_seal"
    FORCE = "force"
    TRAVEL_LIMIT = "travel_limit"
    TIMEOUT = "timeout"


@dataclass
class ContactResult:
    """What `Arm.descend_until_contact` measured at the moment the descent stopped."""

    q: np.ndarray  # joint angles at contact (rad), the source of the label through forward kinematics
    tcp_pose: np.ndarray  # 4x4 T_base_tool as the controller reported it at contact
    force: float  # magnitude of the TCP force at contact (N)
    reason: StopReason
    travel: float  # distance descended (m)
    vacuum: float = 0.0  # vacuum level at the moment of stopping, 0..1
    # Simulators fill this (e.g. "surface_z": the true surface height under the cup, "item": its name).
    ground_truth: dict[str, Any] = field(default_factory=dict)
    backdated_s: float = 0.0  # q and tcp_pose are of this long before the stop (the seal input's latency)


# ----------------------------------------------------------------------------------------- contracts
class _Device(abc.ABC):
    """connect/close plus the context-manager protocol shared by every driver."""

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Camera(_Device):
    serial: str = ""

    @abc.abstractmethod
    def read(self, timeout: float | None = None) -> Frame:
        """Next frame; raises `CameraTimeout` if none arrives within `timeout` seconds."""

    @property
    @abc.abstractmethod
    def intrinsics(self) -> Intrinsics: ...

    def clock(self) -> float | None:
        """Now, on the clock `Frame.timestamp` is stamped with (see there): the host's wall clock unless a
        driver says otherwise; None where frames are recorded, so that no stamp can be compared with now."""
        return time.time()


class Arm(_Device):
    @abc.abstractmethod
    def joint_positions(self) -> np.ndarray:
        """Actual joint angles (rad), shape (6,)."""

    @abc.abstractmethod
    def tcp_pose(self) -> np.ndarray:
        """Actual T_base_tool (4x4)."""

    def joint_speeds(self) -> np.ndarray | None:
        """Actual joint speeds (rad/s), shape (6,); None where the driver cannot tell (the loop then compares
        joint readings a moment apart to see that the arm stands still)."""
        return None

    @abc.abstractmethod
    def move_to(self, pose: np.ndarray, speed: float, acceleration: float) -> None:
        """Linear move of the tool to `pose` (4x4) at `speed` m/s; blocks until reached."""

    @abc.abstractmethod
    def move_joints(self, q: np.ndarray, speed: float, acceleration: float) -> None:
        """Joint-space move to `q` at `speed` rad/s; blocks until reached."""

    def move_to_while(self, pose: np.ndarray, speed: float, acceleration: float, during: Callable[[], None]) -> None:
        """`move_to`, calling `during()` again and again while the arm moves (the loop captures the next
        frame during a carry once the arm has left the camera's view of the pick bin). `during` must return
        soon and raise nothing. A driver that cannot watch its moves calls it once, after the move."""
        self.move_to(pose, speed, acceleration)
        during()

    def move_path(self, path: Sequence[Waypoint], force_threshold: float | None = None,
                  during: Callable[[], None] | None = None) -> ContactResult | None:
        """One linear motion through `path` (drivers.path: each waypoint's speed, acceleration and blend radius), the
        arm not stopping at a blended waypoint; blocks until the last is reached. With `force_threshold`, a last
        segment straight down is watched as a guarded descent is: a surface met on the way stops it there and its
        ContactResult is returned (reason FORCE); None when the path ran to its end. `during()`, if given, is called
        again and again while the arm moves (as move_to_while's: it must return soon and raise nothing). A driver that
        cannot blend (this default) stops at every waypoint: a move_to each (then `during()`), the last straight-down
        one a descend_until_contact."""
        for i, w in enumerate(path):
            start = self.tcp_pose()[:3, 3]
            drop = start[2] - float(np.asarray(w.pose)[2, 3])
            down = np.linalg.norm(np.asarray(w.pose)[:2, 3] - start[:2]) < 1e-4 and drop > 1e-4
            if i == len(path) - 1 and force_threshold is not None and down:
                result = self.descend_until_contact(w.speed, drop, force_threshold, None)
                return None if result.reason == StopReason.TRAVEL_LIMIT else result
            self.move_to(w.pose, w.speed, w.acceleration)
            if during is not None:
                during()
        return None

    @abc.abstractmethod
    def descend_until_contact(self, speed: float, max_travel: float, force_threshold: float,
                              gripper: Gripper | None = None) -> ContactResult:
        """Move the tool straight down (-z of base) at `speed` until the gripper reports a seal, the
        TCP force exceeds `force_threshold` N, or `max_travel` m is covered; then stop and report."""

    @abc.abstractmethod
    def is_protective_stopped(self) -> bool: ...

    @abc.abstractmethod
    def recover(self) -> None:
        """Clear a protective stop so motion can resume; raises `ProtectiveStop` if it cannot."""

    def tcp_force(self) -> np.ndarray:
        """TCP wrench (Fx, Fy, Fz, Tx, Ty, Tz); arms without a sensor return zeros."""
        return np.zeros(6)

    held_kg: float = 0.0  # the held item's mass, in the payload beside the tool's (hold_mass)

    def hold_mass(self, kg: float) -> None:
        """A held item of `kg` hangs on the tool: the payload is the tool's plus it, until `hold_mass(0)` after the
        release (a payload that leaves it out reads as a force, and the controller's limits are off by it). An arm
        without a payload model (kinematic sims) only remembers it."""
        self.held_kg = float(kg)


class Gripper(_Device):
    seal_latency_s: float = 0.0  # from the cup sealing to has_seal() reading it (config gripper.seal_latency_s)

    @abc.abstractmethod
    def vacuum_on(self) -> None: ...

    @abc.abstractmethod
    def vacuum_off(self) -> None: ...

    @abc.abstractmethod
    def has_seal(self) -> bool: ...

    @abc.abstractmethod
    def vacuum_level(self) -> float:
        """Vacuum as a fraction of the generator's full vacuum, 0 (ambient) to 1."""

    def force(self) -> float | None:
        """Contact force from a sensor in the tool (N), or None where there is none."""
        return None

    def held_mass(self) -> float | None:
        """The mass (kg) of the item the cup holds, where the gripper knows it (a simulated cup); None where it
        cannot tell (a real cup: the loop takes gripper.item_mass_kg)."""
        return None

    def wait_seal(self, timeout: float, sealed: bool = True) -> bool:
        """Wait up to `timeout` s for `has_seal()` to read `sealed`; returns whether it does. The vacuum takes
        time to build (and to fall), so the seal input lags the contact. Simulated grippers let simulated time
        pass instead of sleeping."""
        deadline = time.monotonic() + max(float(timeout), 0.0)
        while self.has_seal() != sealed:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    def blow_off(self, seconds: float) -> None:
        """With the suction valve closed, blow air into the cup for `seconds` so the item lets go at once; a
        gripper without a blow-off valve does nothing (its vacuum falls by itself)."""
