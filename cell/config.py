"""The cell's configuration: YAML validated on load into typed, frozen objects.

Each schema has one home, and this module composes them into the file a cell reads:

- `camera`, `arm` and `gripper` are unions on `kind` of the sections the driver packages registered in
  `drivers.registry` (realsense, oak and ur by the real drivers' config module; sim, instant, replay and
  ur_emulator by the simulator's), each holding only that driver's fields; `cell.hardware` hands each driver
  its own section. This module names no driver package: `drivers.registry.load_driver_kinds` imports them;
- `training` is `model.config.TrainConfig` itself (what model.train trains); `retrain` is when the daemon
  runs it (cell/retrain.py); `sim` is the simulated world's, the section the simulator's config registered;
- `cell`, `robot`, `bins`, `safety` and `policy` are the cell's own, defined here.

Every section forbids unknown keys, nested ones included, so a typo is an error rather than a silently
ignored setting. A bad file raises `ConfigError` (settings.errors, the one ConfigError every package
raises), whose message names each offending field by its dotted path; the CLI prints it and exits 2.

Hostile files are refused before they cost anything by the one bounded YAML reader (settings.yaml_read:
regular files only, a size limit, no anchors or aliases, bounded nesting, YAML 1.2's core schema), and every
number must be a number (not a boolean or a string), finite and within bounds that keep arrays and loops
sized by the config small (a focal length of 1e300 px or a billion items would otherwise reach numpy).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from drivers import registry
from drivers.config import ArmSection, CameraSection, GripperSection, IntrinsicsSection
from model.config import TrainConfig
from settings.base import Angle, Coord, Point3, Pose, SafePath, Section, Seed, Vec3
from settings.errors import ConfigError
from settings.yaml_read import MAX_CONFIG_BYTES, MAX_YAML_DEPTH, parse_yaml, read_yaml  # noqa: F401 (cell.config's names)

__all__ = ["ARM_KINDS", "CAMERA_KINDS", "GRIPPER_KINDS", "ArmSection", "CameraSection", "Config", "ConfigError",
           "GripperSection", "IntrinsicsSection", "Pose", "RetrainSection", "Section", "SimSection", "TrainConfig",
           "load_config", "parse_config", "read_yaml", "write_config"]

# kind -> the section of that driver, as the driver packages registered them (cell.hardware builds each
# kind with the builder registered beside its section).
CAMERA_KINDS: dict[str, type[CameraSection]] = registry.sections("camera")
ARM_KINDS: dict[str, type[ArmSection]] = registry.sections("arm")
GRIPPER_KINDS: dict[str, type[GripperSection]] = registry.sections("gripper")
SimSection: type[Section] = registry.section("sim") or Section  # no simulator installed: no `sim:` keys


def _by_kind(kinds: dict[str, type[BaseModel]]):
    return Annotated[Union[tuple(kinds.values())], Field(discriminator="kind")]  # noqa: UP007


CameraConfig = _by_kind(CAMERA_KINDS)
ArmConfig = _by_kind(ARM_KINDS)
GripperConfig = _by_kind(GRIPPER_KINDS)
_UNIONS = {"camera": CAMERA_KINDS, "arm": ARM_KINDS, "gripper": GRIPPER_KINDS}


# ------------------------------------------------------------------------------------------ sections
class CellSection(Section):
    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    data_dir: SafePath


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
    # The highest a pile of items reaches above a bin's floor (m): a nearer sensor reading is implausible and
    # becomes a hole for training (model/geometry.py); null: that module's conservative default.
    max_item_height: float | None = Field(default=None, gt=0, le=2.0)


class WorkspaceSection(Section):
    min: Point3
    max: Point3

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceSection:
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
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
    max_approach_speed: float = Field(default=0.25, gt=0, le=1.0)  # the fast guarded approach to a stand-off (m/s)
    # Joint moves (move_joints): their acceleration (rad/s^2), and how far wrist 3 may turn in one (rad): the hose
    # and cables on the tool wrap round the wrist. The peak tool speed of a joint move keeps to max_speed.
    max_joint_acceleration: float = Field(default=3.0, gt=0, le=40.0)
    max_wrist_turn: float = Field(default=1.5708, gt=0, le=6.2832)
    # How far (rad) from tool-down arm.home_q and arm.camera_clear may hold the tool: the loop's Cartesian moves
    # start there and end tool-down, and a half turn is one the controller may take either way.
    tool_down_tolerance: float = Field(default=0.05, gt=0, le=3.1416)


class ApproachSection(Section):
    """The depth-guided approach (cell/approach.py `plan_approach`): fast (guarded) down to a stand-off k * sigma +
    margin over the contact the promoted model predicts (or the sensor's depth with `sensor_sigma`), then the probe
    at descent.speed; the slow descent from travel height wherever the prediction is not to be trusted.
    k and margin may be written negative so that `cell check-config` can say why that is unsafe."""

    guided: bool = True
    k: float = Field(default=3.0, ge=-100.0, le=100.0)  # stand-off in sigmas over the predicted contact
    margin: float = Field(default=0.01, ge=-1.0, le=1.0)  # m added to the stand-off
    speed: float = Field(default=0.25, gt=0, le=3.0)  # m/s of the fast part (<= safety.max_approach_speed)
    # m: a larger sigma takes the slow descent. The variance head under-states its errors on glass, and a larger
    # bound let guided pokes meet glass sigmas early (docs/measurements.md).
    max_sigma: float = Field(default=0.02, gt=0, le=1.0)
    max_disagreement: float = Field(default=0.05, gt=0, le=1.0)  # m: |z-hat - sensor depth| beyond this: slow
    # m the cup's rim must keep from a pick-bin wall's inner face where it goes down (cell.approach.wall_gap), or the
    # slow descent: the arm's absolute accuracy, the bins' taught poses and a tote's wall draft. Neither the camera
    # nor the prediction's sigma is in it: however wrong z-hat is, the arm goes straight down at the xy it was
    # sent to, and the walls are known in the base frame.
    wall_clearance: float = Field(default=0.01, ge=0, le=0.1)
    # No model yet: guide by the sensor's depth (with sensor_sigma, the nearest reading under the cup). Off by
    # default: the sensor is wrong on the very items this cell is for, and through the UR emulator the
    # sensor-guided fast part met items above its stand-off hard enough for the controller's force limit (a
    # protective stop, tests/cell/test_ur_loop.py). Until a model is promoted every poke then takes the slow descent.
    sensor_guided: bool = False
    sensor_sigma: float = Field(default=0.02, gt=0, le=1.0)  # m: the sensor's sigma while no model is promoted
    # m around the cup's rim where the sensor's nearest reading also bounds the stand-off, the model's too: at an
    # item's edge the model, like the pixel, may see the floor beside it (with 0, guided pokes met items over the
    # stand-off: docs/measurements.md).
    footprint_margin: float = Field(default=0.02, ge=0, le=0.2)


class PolicySection(Section):
    """Where to poke: which pixel of the pick bin the next attempt goes to (cell/policy.py `make_policy`)."""

    kind: Literal["random", "above_floor", "uncertainty"] = "random"
    # uncertainty: pixels drawn with odds (1 - mix) * uniform + mix * the model's variance (plus the floor),
    # so mix 0 is the paper's random policy; without a promoted model it is the random policy.
    uncertainty_mix: float = Field(default=0.7, ge=0, le=1)
    variance_floor: float = Field(default=0.005 ** 2, gt=0, le=1.0)  # m^2 added to every pixel's variance
    wall_margin: float = Field(default=0.03, ge=0, le=0.5)  # keep this far from bin walls (m)
    floor_margin: float = Field(default=0.01, ge=0, le=0.5)  # above_floor: min height over the floor (m)
    seed: Seed = 0


class DescentSection(Section):
    """How to descend at the chosen pixel: the probe's speed and force, and the depth-guided approach before it."""

    speed: float = Field(default=0.03, gt=0)  # m/s of the probe (<= safety.max_descent_speed)
    force_threshold: float = Field(default=15.0, gt=0)  # N: the probe stops at this TCP force
    approach: ApproachSection = ApproachSection()  # the depth-guided approach


class EmptyBinSection(Section):
    """When the pick bin is empty, and the bins swap roles (cell/loop.py `PickLoop.check_empty`)."""

    after_failures: int = Field(default=8, ge=1)  # consecutive failures that mean "bin empty"
    depth_tolerance: float = Field(default=0.01, ge=0)  # m; bin region within this of the floor = empty
    detection: Literal["failures", "depth", "any"] = "any"  # any: either criterion
    # Whose depth the "depth" criterion reads: the promoted model's z-hat sees the transparent and mirrored
    # items the sensor misses. auto: empty only when the promoted model's depth and the sensor's both say so (the
    # model vetoes the sensor, a poor model cannot empty a bin the sensor sees items in), else the sensor alone;
    # model: the model's alone.
    source: Literal["auto", "sensor", "model"] = "auto"


class RetrainSection(Section):
    """When the daemon retrains (cell/retrain.py); what it trains is `training:` (model.config.TrainConfig)."""

    enabled: bool = True
    every: int = Field(default=500, ge=1, le=10**9)  # new records between retrainings
    # The retraining process the daemon starts; {data}, {config} and {python} are filled in. Default:
    # python -m model.train on this config.
    command: list[str] | None = None
    # The trainer shares the cell's CPU: it gets all cores but one (0) or this many threads, and a lower
    # priority, so retraining never slows the pick loop (OpenMP threads fighting it for a core run several times
    # slower: docs/measurements.md).
    threads: int = Field(default=0, ge=0, le=1024)
    nice: int = Field(default=10, ge=0, le=19)


# Keys that moved (a file written before the move names them): the old dotted path -> the new one.
_MOVED = {
    **{f"training.{old}": f"retrain.{new}" for old, new in (("retrain_every", "every"), ("enabled", "enabled"),
                                                             ("command", "command"), ("retrain_threads", "threads"),
                                                             ("retrain_nice", "nice"))},
    "policy.descent_speed": "descent.speed", "policy.force_threshold": "descent.force_threshold",
    "policy.approach": "descent.approach",
    **{f"policy.empty_{key}": f"empty_bin.{key}" for key in ("after_failures", "depth_tolerance", "detection", "source")},
}
# Keys that were replaced by one that means something else (its value cannot be carried over): the old dotted path
# -> what to write instead.
_REPLACED = {
    "descent.approach.wall_distance": "descent.approach.wall_clearance, the gap in m between the cup's rim and a wall, "
                                      "not the target's distance from it",
}


class Config(Section):
    cell: CellSection
    camera: CameraConfig
    arm: ArmConfig
    gripper: GripperConfig
    robot: RobotSection = RobotSection()
    bins: BinsSection
    safety: SafetySection
    policy: PolicySection = PolicySection()
    descent: DescentSection = DescentSection()
    empty_bin: EmptyBinSection = EmptyBinSection()
    training: TrainConfig = TrainConfig()
    retrain: RetrainSection = RetrainSection()
    sim: SimSection = SimSection()
    source: SafePath | None = Field(default=None, exclude=True)  # the file this came from

    @model_validator(mode="after")
    def _instant_all_or_none(self) -> Config:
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
def _shown(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _path(loc: tuple) -> list[str]:
    """A pydantic error location as the file's dotted path: the union's member (the `kind` tag pydantic
    inserts after camera, arm and gripper) is not a key of the file, so it is left out."""
    parts = [str(p) for p in loc]
    if len(parts) >= 2 and parts[0] in _UNIONS and parts[1] in _UNIONS[parts[0]]:
        del parts[1]
    return parts


def _describe(err: dict[str, Any]) -> str:
    parts = _path(err["loc"])
    path = ".".join(parts) or "(top level)"
    kind = err["type"]
    if kind in ("extra_forbidden", "unexpected_keyword_argument"):
        if path in _MOVED:
            return f"{path}: unknown key (moved to {_MOVED[path]})"
        if path in _REPLACED:
            return f"{path}: unknown key (replaced by {_REPLACED[path]})"
        return f"{path}: unknown key"
    if kind == "missing":
        return f"{path}: required field is missing"
    if kind == "union_tag_not_found":  # no `kind`: no section to check the other keys against, bar all kinds'
        got, kinds = err.get("input"), _UNIONS.get(parts[0], {}) if parts else {}
        known = set().union(*(k.model_fields for k in kinds.values()))
        unknown = [f"{path}.{k}" for k in got if k not in known] if isinstance(got, dict) and kinds else []
        return f"{path}.kind: required field is missing" + (f" ({', '.join(unknown)}: unknown key)" if unknown else "")
    if kind == "union_tag_invalid":
        kinds = ", ".join(_UNIONS[parts[0]]) if parts and parts[0] in _UNIONS else err["ctx"]["expected_tags"]
        return f"{path}.kind: must be one of {kinds} (got {_shown(err['ctx']['tag'])})"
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
        raise ConfigError("\n".join(f"{source}: {line}" for line in lines)) from None  # one line a problem


def set_dotted(d: dict, dotted: str, value) -> None:
    """Set `value` at a dotted path (e.g. descent.approach.k) of a config as a dict, making missing mappings; a
    list on the way takes an integer key. TypeError names where the path runs into anything else."""
    *parents, leaf = dotted.split(".")
    node = d
    for depth, key in enumerate([*parents, leaf]):
        if isinstance(node, list) and key.isdigit() and int(key) < len(node):
            key = int(key)
        elif not isinstance(node, dict):
            where = ".".join(parents[:depth]) or "the top level"
            raise TypeError(f"{where} must be a mapping to set {dotted}")
        if depth == len(parents):
            node[key] = value
        else:
            node = node.setdefault(key, {}) if isinstance(node, dict) else node[key]


def get_dotted(d: dict, dotted: str):
    """The value at a dotted path of a config as a dict, or None where the path is not there."""
    for key in dotted.split("."):
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return d


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> Config:
    """Read and validate a YAML config. `overrides` maps dotted paths to values (e.g. cell.data_dir)."""
    path = Path(path)
    data = read_yaml(path)
    for dotted, value in (overrides or {}).items():
        try:
            set_dotted(data, dotted, value)
        except TypeError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    cfg = parse_config(data, str(path))
    return cfg.model_copy(update={"source": path})


def write_config(path: str | Path, updates: dict[str, Any], *, yes: bool = False, **kw) -> bool:
    """What a bring-up command found, written into the cell's YAML at `path` (dotted paths to values),
    keeping its comments: the diff is shown and the operator asked first (`yes` skips the question), and
    the edited file must still be a valid config (settings.yaml_edit.write_updates). A file another editor
    changed meanwhile, or one that cannot be written, is a UserError (exit 1): nothing was written."""
    from cell.errors import UserError
    from settings.yaml_edit import FileChanged, write_updates

    def validate(text: str) -> None:
        parse_config(parse_yaml(text, path), str(path))

    try:
        return write_updates(path, updates, yes=yes, validate=validate, **kw)
    except FileChanged as exc:
        raise UserError(str(exc), 1) from None
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename and str(exc.filename) != str(path) else ""
        raise UserError(f"{path}: cannot write it ({exc.strerror or exc}{where}): nothing written", 1) from None
