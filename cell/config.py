"""The cell's configuration: YAML validated on load into typed, frozen objects.

Every section forbids unknown keys, so a typo is an error rather than a silently ignored setting. A bad
file raises `ConfigError`, whose message names each offending field by its dotted path; the CLI prints
it and exits 2.

Hostile files are refused before they cost anything: a file over `MAX_CONFIG_BYTES` is not parsed, YAML
anchors and aliases (the "billion laughs") and nesting deeper than `MAX_YAML_DEPTH` are refused while
parsing, and every number must be finite and within bounds that keep arrays and loops sized by the
config small (a focal length of 1e300 px or a billion items would otherwise reach numpy).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

MAX_CONFIG_BYTES = 1 << 20  # 1 MiB: a config is a few KB; anything bigger is not parsed at all
MAX_YAML_DEPTH = 32  # nesting levels (a config needs 6); deeper files are refused before they recurse
MAX_INT_DIGITS = 40  # longer integer literals are refused before Python converts them
MAX_COORD_M = 100.0  # |x| of any position or size in the base frame (m): a cell is a few metres across
MAX_ANGLE_RAD = 6.2832  # |angle| of rpy, joint angles and rotation vectors: 2 pi, rounded up
MAX_FOCAL_PX = 1e5  # focal lengths above this are not a camera (they size the sensor model's kernels)
MAX_SIM_PIXELS = 1920 * 1080  # a simulated frame costs ~330 bytes a pixel in the sensor model (~0.7 GB here)
MAX_ITEMS = 200  # items the simulated operator drops per bin reset
MAX_SEED = 2**32 - 1  # seeds are non-negative (numpy refuses negative ones) and fit every RNG


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message is meant for a person."""


class Section(BaseModel):
    # allow_inf_nan=False: NaN or an infinity in any float field (poses, intrinsics, bins, limits, filter
    # options, training settings) is an error naming its dotted path, never a value that reaches numpy.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _no_nul(p: Path) -> Path:
    if "\0" in str(p):
        raise ValueError("a path must not contain a NUL character")
    return p


SafePath = Annotated[Path, AfterValidator(_no_nul)]
Coord = Annotated[float, Field(ge=-MAX_COORD_M, le=MAX_COORD_M)]  # a position in the base frame (m)
Angle = Annotated[float, Field(ge=-MAX_ANGLE_RAD, le=MAX_ANGLE_RAD)]  # radians
Seed = Annotated[int, Field(ge=0, le=MAX_SEED)]
Vec3 = tuple[float, float, float]
Point3 = tuple[Coord, Coord, Coord]


class Pose(Section):
    """A rigid transform as translation (m) and roll/pitch/yaw (rad, R = Rz Ry Rx)."""

    xyz: Point3 = (0.0, 0.0, 0.0)
    rpy: tuple[Angle, Angle, Angle] = (0.0, 0.0, 0.0)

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
    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    data_dir: SafePath


class IntrinsicsSection(Section):
    fx: float = Field(gt=0, le=MAX_FOCAL_PX)
    fy: float = Field(gt=0, le=MAX_FOCAL_PX)
    ppx: float  # inside the image: checked with the camera's width and height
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
    recording: SafePath | None = None  # realsense: play this .db3/.bag instead of a live camera; replay: the store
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
    record_to: SafePath | None = None
    # realsense recording / replay store: start again from the first frame at the end instead of stopping.
    loop: bool = False

    @model_validator(mode="after")
    def _replay_needs_recording(self) -> "CameraSection":
        if self.kind == "replay" and self.recording is None:
            raise ValueError("camera.recording (the store directory) is required when camera.kind is 'replay'")
        if self.record_to is not None and (self.kind != "realsense" or self.recording is not None):
            raise ValueError("camera.record_to needs a live realsense camera (kind realsense, no recording)")
        if self.record_to is not None and self.record_to.suffix != ".db3":
            raise ValueError(f"camera.record_to: {self.record_to} must end in .db3 (librealsense 2.59 records "
                             ".db3 only)")
        if self.kind in ("sim", "instant", "ur_emulator") and self.width * self.height > MAX_SIM_PIXELS:
            raise ValueError(f"camera.width: a simulated camera of {self.width} x {self.height} px is larger than "
                             f"MAX_SIM_PIXELS ({MAX_SIM_PIXELS} px, 1920 x 1080): each frame would need "
                             f"~{self.width * self.height * 330 / 2**30:.1f} GiB")
        i = self.intrinsics
        if i is not None:
            for name, c, size, axis in (("ppx", i.ppx, self.width, "width"), ("ppy", i.ppy, self.height, "height")):
                if not 0 <= c <= size:
                    raise ValueError(f"camera.intrinsics.{name}: the principal point {c} px is outside the "
                                     f"image (0..camera.{axis} {size} px)")
        return self


class ArmSection(Section):
    kind: Literal["sim", "ur", "replay", "instant"]
    host: str = "127.0.0.1"  # ur: the controller's address
    connect_retries: int = Field(default=5, ge=0, le=100)
    frequency_hz: float = Field(default=500.0, gt=0, le=1000)  # ur: RTDE control frequency
    encoder_noise_rad: float = Field(default=1e-5, ge=0, le=0.01)  # sim: joint encoder noise (std)
    home_q: tuple[Angle, Angle, Angle, Angle, Angle, Angle] = (2.8409, -1.6955, 1.9129, -1.7882, -1.5708, 1.2701)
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
    model: str = Field(default="ur5e", min_length=1)  # a built-in name (ur5e, ur10e, ur5) or a URDF path
    # x y z (m), rx ry rz (rotation vector, rad)
    tool_offset: tuple[Coord, Coord, Coord, Angle, Angle, Angle] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    calibration: SafePath | None = None  # the controller's calibration.conf (DH deltas), if any


class BinSection(Section):
    """A bin as a box: `pose` is the centre of its floor (inner), `size` its inner x, y, z extent."""

    pose: Pose
    size: Point3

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
    min: Point3
    max: Point3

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
    seed: Seed = 0


class TrainingSection(Section):
    retrain_every: int = Field(default=500, ge=1, le=10**9)  # new records between retrainings
    enabled: bool = True
    # The retraining process the daemon starts; {data} and {config} are filled in. Default: model.train.
    command: list[str] | None = None
    # The trainer shares the cell's CPU: it gets all cores but one (0) or this many threads, and a lower
    # priority, so retraining never slows the pick loop (OpenMP threads fighting it for a core run ~9x slower).
    retrain_threads: int = Field(default=0, ge=0, le=1024)
    retrain_nice: int = Field(default=10, ge=0, le=19)
    backbone: str = Field(default="small", min_length=1, max_length=64)
    image_size: int = Field(default=64, ge=16, le=1024)
    epochs: int = Field(default=20, ge=1, le=100_000)
    batch_size: int = Field(default=32, ge=1, le=65_536)
    lr: float = Field(default=1e-3, gt=0, le=10)
    loss: Literal["mdbp", "lldbp"] = "mdbp"
    use_depth: bool = True
    device: str = Field(default="auto", min_length=1, max_length=64)
    pretrained: SafePath | None = None  # a local backbone weights file; nothing is downloaded
    # The rest mirrors model.config.TrainConfig (documented there; a test keeps the two in step).
    weight_decay: float = Field(default=1e-4, ge=0)
    lambda_pos: float = Field(default=1.0, ge=0)  # J_Z weight of successful picks
    lambda_neg: float = Field(default=1.0, ge=0)  # J_Z weight of failed picks
    lambda_v: float = Field(default=1.0, ge=0)  # M-DbP weight of J_V
    nll_beta: float = Field(default=0.5, ge=0, le=1)  # LL-DbP beta-NLL exponent (0: plain NLL)
    warmup_epochs: int = Field(default=0, ge=0, le=100_000)  # LL-DbP: epochs of J_Z alone first
    depth_scale: float = Field(default=0.1, gt=0)  # m: the network's output unit
    input_skip: bool = True  # the inputs also enter the full-resolution convs (sharp edges)
    augment: bool = True  # flips (moving g) and colour jitter
    jitter: float = Field(default=0.2, ge=0, lt=1)
    grad_clip: float = Field(default=1.0, ge=0)
    num_workers: int = Field(default=2, ge=0, le=256)
    cache: Literal["auto", "always", "never"] = "auto"  # decoded frames in memory
    cache_max_mb: int = Field(default=2048, ge=0, le=1 << 20)
    eval_every: int = Field(default=1, ge=1, le=100_000)
    seed: Seed = 0
    min_train: int = Field(default=16, ge=1, le=10**9)
    exclude_reasons: tuple[str, ...] = ("travel_limit", "timeout")  # stops that touched nothing
    amp: bool = True  # bf16 autocast on CUDA


class SimSection(Section):
    seed: Seed = 0
    items: list[SafePath] = Field(default_factory=lambda: [Path("config/items/consumer.yaml")], max_length=64)
    # items dropped per bin reset, inclusive range [lo, hi]
    n_items: tuple[Annotated[int, Field(ge=0, le=MAX_ITEMS)], Annotated[int, Field(ge=0, le=MAX_ITEMS)]] = (10, 20)
    auto_reset_after_swaps: int = Field(default=0, ge=0)  # sim operator: reset bins after N swaps (0: never)
    early_retract_fraction: float = Field(default=0.05, ge=0, le=1)
    # Physics and suction of the simulated world (sim_drivers/world.py, sim_drivers/sim_robot.py).
    # MuJoCo step (s); settling a pile takes up to settle_max_s / timestep steps
    timestep: float = Field(default=0.005, ge=1e-4, le=0.02)
    settle_max_s: float = Field(default=3.0, gt=0, le=30)  # most physics time spent settling a pile (s)
    vacuum_kpa: float = Field(default=75.0, gt=0, le=101.325)  # the generator's full vacuum below ambient
    max_seal_tilt_deg: float = Field(default=35.0, gt=0, lt=90)  # surface tilt at which the cup cannot seal
    lift_safety_factor: float = Field(default=3.0, ge=1, le=20)  # hold force / weight needed to keep an item

    @field_validator("n_items")
    @classmethod
    def _ordered_range(cls, v: tuple[int, int]) -> tuple[int, int]:
        if v[0] > v[1]:
            raise ValueError("must be [lo, hi] with lo <= hi (a reversed range drops nothing sensible)")
        return v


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
    source: SafePath | None = Field(default=None, exclude=True)  # the file this came from

    @model_validator(mode="after")
    def _sim_camera_needs_intrinsics(self) -> "Config":
        if self.camera.kind in ("sim", "instant") and self.camera.intrinsics is None:
            raise ValueError(f"camera.intrinsics is required when camera.kind is '{self.camera.kind}'")
        kinds = {"camera.kind": self.camera.kind, "arm.kind": self.arm.kind, "gripper.kind": self.gripper.kind}
        if "instant" in kinds.values() and set(kinds.values()) != {"instant"}:
            other = next(k for k, v in kinds.items() if v != "instant")
            raise ValueError(f"{other}: camera, arm and gripper must all be 'instant' when one is "
                             f"(got {', '.join(f'{k} {v}' for k, v in kinds.items())})")
        return self

    def resolve(self, path: Path) -> Path:
        """A path from the config, relative to the current directory (as a user types them)."""
        return path.expanduser()

    def as_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# ----------------------------------------------------------------------------------------- loading
class _StrictLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses what a config never needs and an attacker would use: anchors and
    aliases (an alias bomb expands a few hundred bytes into billions of nodes), nesting deeper than
    MAX_YAML_DEPTH (PyYAML composes recursively), integer literals too long to convert cheaply, and
    duplicate keys (the second silently replaced the first)."""

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise yaml.composer.ComposerError(None, None, f"aliases (*{event.anchor}) are not allowed in a config",
                                              event.start_mark)
        if getattr(event, "anchor", None) is not None:
            raise yaml.composer.ComposerError(None, None, f"anchors (&{event.anchor}) are not allowed in a config",
                                              event.start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested more than {MAX_YAML_DEPTH} levels deep",
                                                  event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_yaml_int(self, node):
        digits = sum(c.isdigit() for c in str(node.value))
        if digits > MAX_INT_DIGITS:
            raise yaml.constructor.ConstructorError(None, None, f"an integer of {digits} digits is too long "
                                                    f"(at most {MAX_INT_DIGITS})", node.start_mark)
        return super().construct_yaml_int(node)

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: set = set()
            for key_node, _ in node.value:
                if isinstance(key_node, yaml.ScalarNode):
                    key = (key_node.tag, key_node.value)
                    if key in seen and key_node.tag != "tag:yaml.org,2002:merge":
                        raise yaml.constructor.ConstructorError(
                            None, None, f"duplicate key {key_node.value!r}", key_node.start_mark)
                    seen.add(key)
        return super().construct_mapping(node, deep)


_StrictLoader.add_constructor("tag:yaml.org,2002:int", _StrictLoader.construct_yaml_int)


def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


def read_yaml(path: str | Path, what: str = "config file") -> Any:
    """Parse a YAML file written by a person, with bounded cost: at most MAX_CONFIG_BYTES read (the size
    is checked before parsing), UTF-8 text only, no anchors or aliases, at most MAX_YAML_DEPTH levels.
    Every failure is a one-line ConfigError naming the file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: larger than the {MAX_CONFIG_BYTES / 2**20:g} MiB size limit for a {what} "
                          f"(cell.config.MAX_CONFIG_BYTES): not parsed")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text {what} (invalid UTF-8 at byte {exc.start})") from None
    try:
        loader = _StrictLoader(text)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        why = ": ".join(str(part) for part in (exc.context, exc.problem) if part) or str(exc)
        raise ConfigError(f"{path}: not valid YAML{where}: {_one_line(why)}") from None
    except yaml.reader.ReaderError as exc:
        char = f"#x{exc.character:04x}" if isinstance(exc.character, int) else repr(exc.character)
        raise ConfigError(f"{path}: not a text {what} (unacceptable character {char} at position "
                          f"{exc.position})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {_one_line(exc)}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to parse") from None
    except (ValueError, TypeError, OverflowError) as exc:  # a constructor's conversion (dates, numbers)
        raise ConfigError(f"{path}: not valid YAML: {_one_line(exc)}") from None


def _shown(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _describe(err: dict[str, Any]) -> str:
    path = ".".join(str(p) for p in err["loc"]) or "(top level)"
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"{path}: unknown key"
    if kind == "missing":
        return f"{path}: required field is missing"
    msg = err["msg"].removeprefix("Value error, ")
    head = msg.split(" ", 1)[0].rstrip(":")
    names_field = "." in head and head.split(".", 1)[0] in Config.model_fields
    if names_field and (path == "(top level)" or head.startswith(path)):
        return msg  # the validator named the field itself (a rule across fields)
    got = err.get("input")
    shown = "" if isinstance(got, (dict, list)) or got is None else f" (got {_shown(got)})"
    return f"{path}: {msg}{shown}"


def parse_config(data: Any, source: str = "<config>") -> Config:
    if data is None:
        raise ConfigError(f"{source}: the file is empty (expected a mapping of sections)")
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
    data = read_yaml(path)
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for depth, key in enumerate([*parents, None]):
            if not isinstance(node, dict):
                where = ".".join(parents[:depth]) or "the top level"
                raise ConfigError(f"{path}: {where} must be a mapping to set {dotted}")
            if key is not None:
                node = node.setdefault(key, {})
        node[leaf] = value
    cfg = parse_config(data, str(path))
    return cfg.model_copy(update={"source": path})
