"""The config sections of the real drivers (`camera.kind` realsense and oak, `arm.kind` and `gripper.kind`
ur), and what every camera, arm and gripper section has in common. Each driver's `from_config` takes its
own section; `drivers.kinds` registers each kind's section with its builder in `drivers.registry`, from which
`cell.config` composes unions on `kind` (with the simulated kinds), so a section holds only the fields of the
driver it names and a typo anywhere is an error.

Light on purpose (pydantic only, no SDK): validating a config never imports a driver.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import AliasChoices, Field, PlainValidator, model_validator

from settings.base import JointAngles, Pose, SafePath, Section

MAX_FOCAL_PX = 1e5  # focal lengths above this are not a camera (they size the sensor model's kernels)
HOME_Q = (2.8409, -1.6955, 1.9129, -1.7882, -1.5708, -1.8715)  # tool down, 0.25 m above the middle of the bins


class IntrinsicsSection(Section):
    fx: float = Field(gt=0, le=MAX_FOCAL_PX)
    fy: float = Field(gt=0, le=MAX_FOCAL_PX)
    ppx: float  # inside the image: checked with the camera's width and height
    ppy: float
    model: Literal["brown_conrady", "none"] = "brown_conrady"
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


# ------------------------------------------------------------------------------------ common parts
class CameraSection(Section):
    """What the pick loop reads of any camera: the image size, its pose and how long to wait for it."""

    kind: str
    width: int = Field(gt=0, le=4096)
    height: int = Field(gt=0, le=4096)
    fps: int = Field(default=30, gt=0, le=300)
    timeout_s: float = Field(default=2.0, gt=0, le=60)
    retries: int = Field(default=3, ge=0, le=100)  # read retries with backoff before the loop pauses
    # Camera pose in the robot base frame. Real cells get this from hand-eye calibration.
    T_base_cam: Pose


# Tool down, tooltip at (0.25, 0, 0.45) m: folded back over the robot's base and high, outside the view of a
# camera looking down on the bins (kinematics.arm_view; cell check-config tests it against the config's bins).
CLEAR_Q = (2.5792, -2.1569, 1.6714, -1.0853, -1.5708, -2.1332)


class ClearPose(Section):
    """Where the arm waits while the camera captures: joint angles `q` (reached by a joint move) or a tool
    pose `pose` (xyz + rpy in the base frame, reached by a linear move). Exactly one of the two."""

    q: JointAngles | None = None
    pose: Pose | None = None

    @model_validator(mode="after")
    def _one(self) -> ClearPose:
        if (self.q is None) == (self.pose is None):
            raise ValueError("give exactly one of q (joint angles) or pose (xyz + rpy)")
        return self


class ArmSection(Section):
    kind: str
    home_q: JointAngles = HOME_Q
    # Every capture is taken here, after the motion has ended (cell/loop.py). null: capture wherever the arm
    # stands, only for a camera the arm can never come between (the bins are then photographed with the arm).
    camera_clear: ClearPose | None = ClearPose(q=CLEAR_Q)
    # After a carry, capture the next frame at the place bin when the arm's proxies are out of the pick bin's
    # image region (kinematics.arm_view), saving the move to camera_clear.
    capture_ahead: bool = True
    # After a poke that carried nothing, its frame serves the next poke (no move to camera_clear, no capture) up
    # to this many times, where that poke lands at least reuse_radius (m, base x/y) from every poke made since the
    # frame was exposed: a missed poke nudges what the cup pressed, not the pile away from it (cell/frame_reuse.py).
    # 0: a fresh frame for every poke.
    reuse_after_miss: int = Field(default=0, ge=0, le=10)
    reuse_radius: float = Field(default=0.08, ge=0.02, le=1.0)
    # Metres added around the arm's capsule proxies by that view test and by check-config's test of
    # camera_clear: the proxies follow the DH chain, the real housings and the calibration differ a little.
    view_margin: float = Field(default=0.02, ge=0, le=0.2)


class StopCompression(Section):
    """How far the cup is pressed (m) when a descent stops on each reason, as `cell gripper check` measures it from
    where the force first passes its contact force: a seal stop (back-dated as the driver does it) presses less than
    a force stop, and may end short of that point (a negative figure). Labels are corrected by the difference, and a
    travel limit's or a timeout's by its force's share of `force` (cell/labels.py)."""

    seal: float = Field(ge=-0.01, le=0.05)
    force: float = Field(ge=0, le=0.05)


class GripperSection(Section):
    kind: str
    cup_diameter: float = Field(default=0.034, gt=0, le=0.2)  # suction cup diameter (m)
    compression: float = Field(default=0.004, ge=0, le=0.05)  # cup compression before seal or force (m)
    # Measured per stop reason by `cell gripper check` (null: not measured, every label as if a force stop).
    stop_compression: StopCompression | None = None
    # The seal input lags the contact (ejector, hose and switch take 50-300 ms): after the descent stops the
    # loop waits up to this long at the contact pose for a seal before it labels the poke a failure.
    seal_wait_s: float = Field(default=0.35, ge=0, le=2.0)
    # Measured time from the cup sealing to the seal input reading high (0: not measured). A descent that the
    # seal stopped reports the joint angles of that long before (RTDE samples buffered on the host), so the
    # label is where the cup sealed, not where the switch caught up.
    seal_latency_s: float = Field(default=0.0, ge=0, le=1.0)
    # Release at the place bin: a blow-off valve on this digital output (same bank as the suction valve; None:
    # there is none, a simulated tool has one with any number) opens for `release_s` after the suction valve
    # closes; the seal must then read gone within `release_timeout_s`, or the cell pauses.
    blowoff_output: int | None = Field(default=None, ge=0, le=7)
    release_s: float = Field(default=0.1, ge=0, le=2.0)
    release_timeout_s: float = Field(default=0.5, gt=0, le=5.0)
    # A held item: how far (m) the tallest one hangs below the cup (the guard keeps it above the bins' rims
    # outside a bin, so safety.clearance must leave room for it), and its mass (kg), added to the arm's payload
    # while it is held where the gripper cannot weigh it (a real cup cannot; the simulated one knows its item).
    max_item_height: float = Field(default=0.06, ge=0, le=1.0)
    item_mass_kg: float = Field(default=0.5, ge=0, le=10.0)


# The datasheet's depth field of view (H x V, degrees) at the configured width x height: `cell check-config` checks
# with it that both bins lie inside the depth image before a camera is connected (kinematics.camera.VIEW_MARGIN);
# at connect the driver checks again with the intrinsics the camera reports. None: checked at connect only.
DepthFov = tuple[Annotated[float, Field(gt=0, lt=180)], Annotated[float, Field(gt=0, lt=180)]]


# --------------------------------------------------------------------------------------- RealSense
def _option(*aliases: str):
    """A filter option: finite (the schema's rule), its range is librealsense's (checked when the filter
    is built); besides rs.option's own name it takes the short names drivers.realsense accepts."""
    return Field(default=None, validation_alias=AliasChoices(*aliases))


class DecimationFilter(Section):
    filter_magnitude: float | None = _option("filter_magnitude", "magnitude")


class ThresholdFilter(Section):
    min_distance: float | None = _option("min_distance")
    max_distance: float | None = _option("max_distance")


class SpatialFilter(Section):
    filter_magnitude: float | None = _option("filter_magnitude", "magnitude")
    filter_smooth_alpha: float | None = _option("filter_smooth_alpha", "smooth_alpha", "alpha")
    filter_smooth_delta: float | None = _option("filter_smooth_delta", "smooth_delta", "delta")
    holes_fill: float | None = _option("holes_fill", "persistence")


class TemporalFilter(Section):
    filter_smooth_alpha: float | None = _option("filter_smooth_alpha", "smooth_alpha", "alpha")
    filter_smooth_delta: float | None = _option("filter_smooth_delta", "smooth_delta", "delta")
    holes_fill: float | None = _option("holes_fill", "persistence")  # the persistence control


class HoleFillingFilter(Section):
    holes_fill: float | None = _option("holes_fill", "persistence")


class RealSenseFilters(Section):
    """librealsense post-processing, by filter name with its options; applied in librealsense's
    recommended order whatever the order here (see drivers/realsense.py)."""

    decimation: DecimationFilter | None = None
    threshold: ThresholdFilter | None = None
    spatial: SpatialFilter | None = None
    temporal: TemporalFilter | None = None
    hole_filling: HoleFillingFilter | None = None

    def options(self) -> dict[str, dict[str, float]]:
        """{filter: {option: value}} of the filters and options set, as `build_filters` takes them."""
        return {name: f.model_dump(exclude_none=True) for name in type(self).model_fields
                if (f := getattr(self, name)) is not None}


# librealsense's rs.rs400_visual_preset names (tests/drivers/test_realsense_options.py checks them against pyrealsense2).
RS400_VISUAL_PRESETS = ("custom", "default", "hand", "high_accuracy", "high_density", "medium_density",
                        "remove_ir_pattern", "edge_enhancement")


def auto_or_range(lo: float, hi: float, unit: str):
    """"auto" (the option's auto control on), or a number in lo..hi `unit`, which locks it (auto off)."""
    def check(value: Any) -> float | str:
        if value == "auto":
            return "auto"
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and lo <= value <= hi:
            return float(value)
        raise ValueError(f"must be auto or a number in {lo:g}..{hi:g} {unit}")
    return Annotated[Literal["auto"] | float, PlainValidator(check)]


class RealSenseOptions(Section):
    """Sensor options set at connect and again after every hardware reset (the camera comes back with its
    defaults), each checked against the camera's own range and read back (see drivers/realsense.py). None
    leaves an option as the camera has it; "auto" turns the option's auto control on; a number locks it. The
    bounds here are the D400 family's (librealsense's option ranges of a D415/D435: rs-enumerate-devices -o);
    a camera with a narrower range (the D415's laser power moves in steps of 30 mW) refuses the rest at connect."""

    visual_preset: Literal[RS400_VISUAL_PRESETS] | None = None  # set first: a preset rewrites the others
    laser_power: float | None = Field(default=None, ge=0, le=360)  # mW, the projector's power (D415: 0..360 by 30)
    emitter: bool | None = None  # the IR projector on or off (set after laser_power, which turns it on)
    depth_exposure: auto_or_range(1, 165000, "microseconds") | None = None  # depth sensor (both IR imagers)
    exposure: auto_or_range(1, 10000, "x 0.1 ms") | None = None  # colour sensor (D400 RGB: in 0.1 ms units)
    white_balance: auto_or_range(2800, 6500, "kelvin") | None = None  # colour sensor


class RealSenseCameraSection(CameraSection):
    kind: Literal["realsense"]
    serial: str | None = None  # select a physical camera; None takes the first one found
    recording: SafePath | None = None  # play this .db3/.bag instead of a live camera
    record_to: SafePath | None = None  # live: also record the stream to this .db3 file, playable as `recording`
    loop: bool = False  # a recording: start again from the first frame at the end instead of stopping
    warmup_frames: int = Field(default=10, ge=0, le=1000)  # frames dropped after connect and after a reset
    filters: RealSenseFilters = RealSenseFilters()
    options: RealSenseOptions = RealSenseOptions()
    depth_fov_deg: DepthFov | None = None  # D415: (65, 40); D435/D455: (87, 58)

    @model_validator(mode="after")
    def _record_live_to_db3(self) -> RealSenseCameraSection:
        if self.record_to is not None and self.recording is not None:
            raise ValueError("camera.record_to needs a live realsense camera (kind realsense, no recording)")
        if self.record_to is not None and self.record_to.suffix != ".db3":
            raise ValueError(f"camera.record_to: {self.record_to} must end in .db3 (librealsense 2.59 records "
                             ".db3 only)")
        return self


# --------------------------------------------------------------------------------------------- OAK
# depthai 3.x's dai.node.StereoDepth.PresetMode names (tests/drivers/test_oak_stereo.py checks them against depthai).
OAK_STEREO_PRESETS = ("FAST_ACCURACY", "FAST_DENSITY", "DEFAULT", "FACE", "HIGH_DETAIL", "ROBOTICS", "DENSITY", "ACCURACY")


class OakCameraSection(CameraSection):
    kind: Literal["oak"]
    serial: str | None = None  # select a physical camera (its MxId); None takes the first one found
    warmup_frames: int = Field(default=10, ge=0, le=1000)  # frames dropped after connect and after a reconnect
    # The OAK-D Pro's IR illuminators, intensity 0..1 (0 off), set at every (re)connect; None leaves them as the
    # device boots (off). Models without them (OAK-D, OAK-D Lite) refuse a non-zero intensity: set 0 or null there.
    # The dots are on by default at Luxonis' documented 0.5 (docs: IR perception): the texture stereo matches on.
    ir_dot_projector: float | None = Field(default=0.5, ge=0, le=1)  # the dot pattern stereo matches on
    ir_flood_light: float | None = Field(default=None, ge=0, le=1)  # even IR light for dark scenes (it fades the dots)
    # StereoDepth (drivers/oak.py StereoSettings): the mono pair at its native 800p, sub-pixel disparity and the
    # left-right check on, as depthai's docs recommend for accuracy; extended disparity halves the minimum depth.
    stereo_resolution: Literal["400p", "720p", "800p"] = "800p"
    stereo_preset: Literal[OAK_STEREO_PRESETS] = "ROBOTICS"  # set first; the switches below override it
    subpixel: bool = True
    lr_check: bool = True
    extended_disparity: bool = False
    depth_fov_deg: DepthFov | None = None  # OAK-D Pro (depth aligned to its colour camera): about (69, 54) at 4:3


# ---------------------------------------------------------------------------------------------- UR
class URArmSection(ArmSection):
    kind: Literal["ur"]
    host: str = "127.0.0.1"  # the controller's address
    connect_retries: int = Field(default=5, ge=0, le=100)
    frequency_hz: float = Field(default=500.0, gt=0, le=1000)  # RTDE control frequency
    # The controller's hold-off after a protective stop before it may be unlocked (5 s on UR controllers);
    # the UR emulator uses the same number.
    protective_stop_holdoff_s: float = Field(default=5.0, ge=0, le=60)
    emulator_port: int = Field(default=30200, gt=0, lt=65536)  # the UR emulator's admin/frames port
    # The tool's payload, set with the TCP after every script upload (a program starts with the installation's):
    # mass (kg; a UR5e carries at most 5) and centre of gravity in the flange frame (m).
    payload_kg: float = Field(default=0.0, ge=0, le=35)
    payload_cog: tuple[float, float, float] = Field(default=(0.0, 0.0, 0.0))
    # A fieldbus adapter (EtherNet/IP, PROFINET, MODBUS) holding RTDE input registers 0-23: ur_rtde then uses
    # 24-47 (its FLAG_UPPER_RANGE_REGISTERS / use_upper_range_registers).
    use_upper_range_registers: bool = False

    @model_validator(mode="after")
    def _cog_near_the_flange(self) -> URArmSection:
        if any(abs(c) > 1.0 for c in self.payload_cog):
            raise ValueError(f"arm.payload_cog: {list(self.payload_cog)} is more than 1 m from the flange (metres?)")
        return self


class URGripperSection(GripperSection):
    """How the vacuum generator is wired to the controller."""

    kind: Literal["ur"]
    valve_output: int = Field(default=0, ge=0, le=7)  # digital output driving the suction valve
    tool_output: bool = True  # True: a tool digital output; False: a standard digital output
    vacuum_input: int = Field(default=0, ge=0, le=7)  # digital input that is high at seal
    vacuum_analog_input: int | None = Field(default=None, ge=0, le=1)  # analog vacuum sensor, if wired
    seal_threshold: float = Field(default=0.6, gt=0, le=1)  # vacuum fraction that counts as a seal
    tool_input: bool = True  # vacuum_input is a tool digital input (True) or a standard one (False)
    vacuum_analog_full_scale: float = Field(default=10.0, gt=0, le=30)  # sensor volts at full vacuum
    # Polarity of the wiring: a valve that opens when its output is low (a normally-open valve on a relay that
    # inverts), and a vacuum switch whose input is low at seal (a normally-closed contact, PNP/NPN the other way).
    valve_active_low: bool = False
    vacuum_input_active_low: bool = False

    @model_validator(mode="after")
    def _blowoff_wiring(self) -> URGripperSection:
        b = self.blowoff_output
        if b is not None and b == self.valve_output:
            raise ValueError(f"gripper.blowoff_output: {b} is the suction valve's output (gripper.valve_output)")
        if b is not None and self.tool_output and b > 1:
            raise ValueError(f"gripper.blowoff_output: the tool has digital outputs 0 and 1, got {b} "
                             "(the blow-off is on the suction valve's bank: gripper.tool_output)")
        return self
