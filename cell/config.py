"""The cell's configuration: YAML validated on load into typed, frozen objects.

Every section forbids unknown keys, so a typo is an error rather than a silently ignored setting. A bad
file raises `ConfigError`, whose message names each offending field by its dotted path; the CLI prints
it and exits 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

Vec3 = tuple[float, float, float]


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message is meant for a person."""


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Pose(Section):
    """A rigid transform as translation (m) and roll/pitch/yaw (rad, R = Rz Ry Rx)."""

    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        r, p, y = self.rpy
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
        T = np.eye(4)
        T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]]
        T[:3, 3] = self.xyz
        return T


# ------------------------------------------------------------------------------------------ sections
class CellSection(Section):
    id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    data_dir: Path


class IntrinsicsSection(Section):
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    ppx: float
    ppy: float
    model: Literal["brown_conrady", "none"] = "brown_conrady"
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


class CameraSection(Section):
    # instant: test double; ur_emulator: frames of the UR emulator's sim world (arm.host, arm.emulator_port)
    kind: Literal["sim", "realsense", "oak", "replay", "instant", "ur_emulator"]
    width: int = Field(gt=0, le=4096)
    height: int = Field(gt=0, le=4096)
    fps: int = Field(default=30, gt=0, le=300)
    serial: str | None = None  # select a physical camera; None takes the first one found
    recording: Path | None = None  # realsense: play this .db3/.bag instead of a live camera; replay: the store
    timeout_s: float = Field(default=2.0, gt=0, le=60)
    retries: int = Field(default=3, ge=0, le=100)  # read retries with backoff before the loop pauses
    warmup_frames: int = Field(default=10, ge=0, le=1000)  # frames discarded after connect (auto-exposure)
    # Camera pose in the robot base frame. Real cells get this from hand-eye calibration.
    T_base_cam: Pose
    # Sim only: the intrinsics of the simulated sensor (real cameras report their own).
    intrinsics: IntrinsicsSection | None = None
    # librealsense post-processing filters by name, with their options (realsense only).
    filters: dict[str, dict[str, float]] = Field(default_factory=dict)
    # Sim only: the structured-light sensor model's parameters (documented in sim_drivers/sensor.py).
    sensor: dict[str, Any] = Field(default_factory=dict)
    # realsense (live): also record the stream to this .db3 file, playable later through `recording`.
    record_to: Path | None = None
    # realsense recording / replay store: start again from the first frame at the end instead of stopping.
    loop: bool = False

    @model_validator(mode="after")
    def _replay_needs_recording(self) -> "CameraSection":
        if self.kind == "replay" and self.recording is None:
            raise ValueError("camera.recording (the store directory) is required when camera.kind is 'replay'")
        if self.record_to is not None and (self.kind != "realsense" or self.recording is not None):
            raise ValueError("camera.record_to needs a live realsense camera (kind realsense, no recording)")
        return self


class ArmSection(Section):
    kind: Literal["sim", "ur", "replay", "instant"]
    host: str = "127.0.0.1"  # ur: the controller's address
    connect_retries: int = Field(default=5, ge=0, le=100)
    frequency_hz: float = Field(default=500.0, gt=0, le=1000)  # ur: RTDE control frequency
    encoder_noise_rad: float = Field(default=1e-5, ge=0, le=0.01)  # sim: joint encoder noise (std)
    home_q: tuple[float, float, float, float, float, float] = (2.8409, -1.6955, 1.9129, -1.7882, -1.5708, 1.2701)
    # ur: the controller's hold-off after a protective stop before it may be unlocked (5 s on UR
    # controllers); the UR emulator uses the same number.
    protective_stop_holdoff_s: float = Field(default=5.0, ge=0, le=60)
    emulator_port: int = Field(default=30200, gt=0, lt=65536)  # ur: the UR emulator's admin/frames port


class GripperSection(Section):
    kind: Literal["sim", "ur", "replay", "instant"]
    cup_diameter: float = Field(default=0.034, gt=0, le=0.2)  # suction cup diameter (m)
    compression: float = Field(default=0.004, ge=0, le=0.05)  # cup compression before seal or force (m)
    # ur: how the vacuum generator is wired to the controller.
    valve_output: int = Field(default=0, ge=0, le=7)  # digital output driving the suction valve
    tool_output: bool = True  # True: a tool digital output; False: a standard digital output
    vacuum_input: int = Field(default=0, ge=0, le=7)  # digital input that is high at seal
    vacuum_analog_input: int | None = Field(default=None, ge=0, le=1)  # analog vacuum sensor, if wired
    seal_threshold: float = Field(default=0.6, gt=0, le=1)  # vacuum fraction that counts as a seal
    tool_input: bool = True  # ur: vacuum_input is a tool digital input (True) or a standard one (False)
    vacuum_analog_full_scale: float = Field(default=10.0, gt=0, le=30)  # ur: sensor volts at full vacuum


class RobotSection(Section):
    model: str = "ur5e"  # a built-in name (ur5e, ur10e, ur5) or a URDF path
    tool_offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    calibration: Path | None = None  # the controller's calibration.conf (DH deltas), if any


class BinSection(Section):
    """A bin as a box: `pose` is the centre of its floor (inner), `size` its inner x, y, z extent."""

    pose: Pose
    size: Vec3

    @field_validator("size")
    @classmethod
    def _positive(cls, v: Vec3) -> Vec3:
        if min(v) <= 0:
            raise ValueError("every bin dimension must be > 0 m")
        return v


class BinsSection(Section):
    pick: BinSection
    place: BinSection


class WorkspaceSection(Section):
    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> "WorkspaceSection":
        if any(lo >= hi for lo, hi in zip(self.min, self.max)):
            raise ValueError("workspace min must be below max on every axis")
        return self


class SafetySection(Section):
    workspace: WorkspaceSection
    max_speed: float = Field(gt=0, le=3.0)  # tool linear speed (m/s)
    max_acceleration: float = Field(gt=0, le=20.0)  # tool linear acceleration (m/s^2)
    max_joint_speed: float = Field(default=1.0, gt=0, le=3.2)  # rad/s
    max_descent_speed: float = Field(default=0.05, gt=0, le=0.5)  # while probing for contact (m/s)
    clearance: float = Field(default=0.10, ge=0, le=1.0)  # safe travel height above the bins' rims (m)
    max_force: float = Field(default=60.0, gt=0, le=500.0)  # the highest contact force allowed (N)


class PolicySection(Section):
    kind: Literal["random", "above_floor"] = "random"
    wall_margin: float = Field(default=0.03, ge=0, le=0.5)  # keep this far from bin walls (m)
    floor_margin: float = Field(default=0.01, ge=0, le=0.5)  # above_floor: min height over the floor (m)
    descent_speed: float = Field(default=0.03, gt=0)
    force_threshold: float = Field(default=15.0, gt=0)  # N
    empty_after_failures: int = Field(default=8, ge=1)  # consecutive failures that mean "bin empty"
    empty_depth_tolerance: float = Field(default=0.01, ge=0)  # m; bin region within this of the floor = empty
    empty_detection: Literal["failures", "depth", "any"] = "any"  # any: either criterion
    seed: int = 0


class TrainingSection(Section):
    retrain_every: int = Field(default=500, ge=1)  # new records between retrainings
    enabled: bool = True
    # The retraining process the daemon starts; {data} and {config} are filled in. Default: model.train.
    command: list[str] | None = None
    # The trainer shares the cell's CPU: it gets all cores but one (0) or this many threads, and a lower
    # priority, so retraining never slows the pick loop (OpenMP threads fighting it for a core run ~9x slower).
    retrain_threads: int = Field(default=0, ge=0)
    retrain_nice: int = Field(default=10, ge=0, le=19)
    backbone: str = "small"
    image_size: int = Field(default=64, ge=16, le=1024)
    epochs: int = Field(default=20, ge=1)
    batch_size: int = Field(default=32, ge=1)
    lr: float = Field(default=1e-3, gt=0)
    loss: Literal["mdbp", "lldbp"] = "mdbp"
    use_depth: bool = True
    device: str = "auto"
    pretrained: Path | None = None  # a local backbone weights file; nothing is downloaded
    # The rest mirrors model.config.TrainConfig (documented there; a test keeps the two in step).
    weight_decay: float = Field(default=1e-4, ge=0)
    lambda_pos: float = Field(default=1.0, ge=0)  # J_Z weight of successful picks
    lambda_neg: float = Field(default=1.0, ge=0)  # J_Z weight of failed picks
    lambda_v: float = Field(default=1.0, ge=0)  # M-DbP weight of J_V
    nll_beta: float = Field(default=0.5, ge=0, le=1)  # LL-DbP beta-NLL exponent (0: plain NLL)
    warmup_epochs: int = Field(default=0, ge=0)  # LL-DbP: epochs of J_Z alone first
    depth_scale: float = Field(default=0.1, gt=0)  # m: the network's output unit
    input_skip: bool = True  # the inputs also enter the full-resolution convs (sharp edges)
    augment: bool = True  # flips (moving g) and colour jitter
    jitter: float = Field(default=0.2, ge=0, lt=1)
    grad_clip: float = Field(default=1.0, ge=0)
    num_workers: int = Field(default=2, ge=0)
    cache: Literal["auto", "always", "never"] = "auto"  # decoded frames in memory
    cache_max_mb: int = Field(default=2048, ge=0)
    eval_every: int = Field(default=1, ge=1)
    seed: int = 0
    min_train: int = Field(default=16, ge=1)
    exclude_reasons: tuple[str, ...] = ("travel_limit", "timeout")  # stops that touched nothing
    amp: bool = True  # bf16 autocast on CUDA


class SimSection(Section):
    seed: int = 0
    items: list[Path] = Field(default_factory=lambda: [Path("config/items/consumer.yaml")])
    n_items: tuple[int, int] = (10, 20)  # items dropped per bin reset, inclusive range
    auto_reset_after_swaps: int = Field(default=0, ge=0)  # sim operator: reset bins after N swaps (0: never)
    early_retract_fraction: float = Field(default=0.05, ge=0, le=1)
    # Physics and suction of the simulated world (sim_drivers/world.py, sim_drivers/sim_robot.py).
    timestep: float = Field(default=0.005, gt=0, le=0.02)  # MuJoCo step (s)
    settle_max_s: float = Field(default=3.0, gt=0, le=30)  # most physics time spent settling a pile (s)
    vacuum_kpa: float = Field(default=75.0, gt=0, le=101.325)  # the generator's full vacuum below ambient
    max_seal_tilt_deg: float = Field(default=35.0, gt=0, lt=90)  # surface tilt at which the cup cannot seal
    lift_safety_factor: float = Field(default=3.0, ge=1, le=20)  # hold force / weight needed to keep an item


class Config(Section):
    cell: CellSection
    camera: CameraSection
    arm: ArmSection
    gripper: GripperSection
    robot: RobotSection = RobotSection()
    bins: BinsSection
    safety: SafetySection
    policy: PolicySection = PolicySection()
    training: TrainingSection = TrainingSection()
    sim: SimSection = SimSection()
    source: Path | None = Field(default=None, exclude=True)  # the file this came from

    @model_validator(mode="after")
    def _sim_camera_needs_intrinsics(self) -> "Config":
        if self.camera.kind in ("sim", "instant") and self.camera.intrinsics is None:
            raise ValueError(f"camera.intrinsics is required when camera.kind is '{self.camera.kind}'")
        return self

    def resolve(self, path: Path) -> Path:
        """A path from the config, relative to the current directory (as a user types them)."""
        return path.expanduser()

    def as_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# ----------------------------------------------------------------------------------------- loading
def _describe(err: dict[str, Any]) -> str:
    path = ".".join(str(p) for p in err["loc"]) or "(top level)"
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"{path}: unknown key"
    if kind == "missing":
        return f"{path}: required field is missing"
    msg = err["msg"].removeprefix("Value error, ")
    got = err.get("input")
    shown = "" if isinstance(got, dict) or got is None else f" (got {got!r})"
    return f"{path}: {msg}{shown}"


def parse_config(data: Any, source: str = "<config>") -> Config:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of sections, got {type(data).__name__}")
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        lines = [_describe(e) for e in exc.errors()]
        raise ConfigError(f"{source}: invalid configuration\n  " + "\n  ".join(lines)) from None


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> Config:
    """Read and validate a YAML config. `overrides` maps dotted paths to values (e.g. cell.data_dir)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}: not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value
    cfg = parse_config(data, str(path))
    return cfg.model_copy(update={"source": path})
