"""Training settings: the one schema of what `model.train` trains, read without `cell`.

`TrainConfig` is a pydantic dataclass: its field annotations carry the bounds (finite numbers only), so
the cell config's `training:` section *is* a TrainConfig (`cell.config` embeds it, and pydantic validates
it there with the rest of the file), and `python -m model.train --config FILE` reads the same section of
the same file. When to retrain (the daemon's schedule, threads, niceness, command) is not a training
setting: it is the cell's `retrain:` section (cell/config.py).

Two kinds of check: the schema's (types, bounds, the loss and cache choices; enforced on every
construction), and `problems()` (the backbone and device names, which need `model.network`'s table;
`from_dict` and the cell's preflight run them). A bad value read by `from_dict` or `load_train_config`
raises `ConfigError` naming `training.FIELD`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, fields
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, ConfigDict, Field, ValidationError, model_validator
from pydantic.dataclasses import dataclass

from settings.base import Seed, refuse_non_numbers
from settings.errors import ConfigError  # noqa: F401 (model.config.ConfigError: the one ConfigError)


def _no_nul(p: str) -> str:
    if "\0" in p:
        raise ValueError("a path must not contain a NUL character")
    return p


def _bounded(kind, **bounds):
    return Annotated[kind, Field(**bounds)]


def _crop(px: int | None) -> int | None:
    if px is not None and px % 32:
        raise ValueError("must be a multiple of 32 (the network's deepest stride), or null")
    return px


@dataclass(frozen=True, config=ConfigDict(extra="forbid", allow_inf_nan=False))
class TrainConfig:
    backbone: _bounded(str, min_length=1, max_length=64) = "small"  # small | resnet18 | resnet34 | resnet50 | resnet101
    image_size: _bounded(int, ge=16, le=1024) = 64  # training width (px); the height keeps the camera's aspect ratio
    epochs: _bounded(int, ge=1, le=100_000) = 20
    batch_size: _bounded(int, ge=1, le=65_536) = 32
    lr: _bounded(float, gt=0, le=10) = 1e-3
    loss: Literal["mdbp", "lldbp"] = "mdbp"
    use_depth: bool = True  # False: the RGB-only variant
    device: _bounded(str, min_length=1, max_length=64) = "auto"  # auto | cpu | cuda | cuda:N
    # local backbone weights file (torchvision R-CNN or ResNet state dict); nothing is downloaded
    pretrained: Annotated[str, AfterValidator(_no_nul)] | None = None
    weight_decay: _bounded(float, ge=0) = 1e-4
    lambda_pos: _bounded(float, ge=0) = 1.0  # weight of successful picks in J_Z (and LL-DbP)
    lambda_neg: _bounded(float, ge=0) = 1.0  # weight of failed picks
    lambda_v: _bounded(float, ge=0) = 1.0  # M-DbP: weight of J_V
    var_target: Literal["r2", "log_r2"] = "r2"  # M-DbP: J_V regresses r^2 (the paper's) or log r^2 (model/losses.py)
    nll_beta: _bounded(float, ge=0, le=1) = 0.5  # LL-DbP: beta-NLL exponent (0 = plain Gaussian NLL)
    warmup_epochs: _bounded(int, ge=0, le=100_000) = 0  # LL-DbP: epochs of J_Z alone before the likelihood
    depth_scale: _bounded(float, gt=0) = 0.1  # m: the network's output unit (see model/network.py)
    input_skip: bool = True  # feed the normalised inputs to the full-resolution convs too (sharp edges)
    augment: bool = True  # flips (g moves along) and colour jitter
    jitter: _bounded(float, ge=0, lt=1) = 0.2  # colour jitter strength
    grad_clip: _bounded(float, ge=0) = 1.0  # max gradient norm (0: off)
    num_workers: _bounded(int, ge=0, le=256) = 2  # data loader processes (also used to fill the in-memory cache)
    # keep decoded frames in memory (auto: if under cache_max_mb)
    cache: Literal["auto", "always", "never"] = "auto"
    cache_max_mb: _bounded(int, ge=0, le=1 << 20) = 2048
    eval_every: _bounded(int, ge=1, le=100_000) = 1  # epochs between validation evaluations
    # Early stopping on validation: at the end, keep the weights of the evaluated epoch with the lowest
    # validation RMSE (every `eval_every` epochs and the last); false: the last epoch's.
    restore_best: bool = True
    # Stop when this many evaluations in a row have not lowered the validation RMSE below the best so far
    # (0: run all `epochs`). The schedule still spans `epochs`, so a run that stops early ends at a higher rate.
    patience: _bounded(int, ge=0, le=100_000) = 0
    seed: Seed = 0
    min_train: _bounded(int, ge=1, le=10**9) = 16  # fewer usable train pokes than this is an error (exit status 3)
    exclude_reasons: tuple[str, ...] = ("travel_limit", "timeout")  # stops that touched nothing
    amp: bool = True  # bf16 autocast on CUDA (ignored on CPU)
    # Train on crop_px x crop_px crops around the poke at the camera's native resolution (image_size is then
    # unused) and evaluate and serve whole native frames; null: whole frames resized to image_size. A multiple of
    # 32; 64 px crops of 128 px frames trained faster but did worse on whole frames (tests/model/test_model_crops.py;
    # docs/measurements.md).
    crop_px: Annotated[int, Field(ge=32, le=1024), AfterValidator(_crop)] | None = None
    # The sensor depth's minimum over the cup's footprint (model/prior.py) as two more input channels, or as
    # the base the network predicts a residual over; cup_world_residual: the residual over the cup's footprint in
    # the base frame (the highest sensed point within the cup's radius of the visible point; needs the stores'
    # cell_geometry); cup_cross_residual: the residual over the mean of the stops consistent with a contact seen at
    # the pixel (model/prior.py world_crossings: where the rim caught a taller neighbour, the pixel does not see where
    # the cup was), the nearest of them and cup_world_residual's reading as two more inputs. Needs use_depth.
    prior: Literal["none", "cup_min_channel", "cup_min_residual", "cup_world_residual", "cup_cross_residual"] = "none"
    cup_diameter: _bounded(float, gt=0, le=0.2) = 0.034  # m: the prior's cup (the cell's gripper.cup_diameter)
    # m: with a base-frame prior, the prior at the cup's radius +- prior_band as two more inputs (0: none): whether
    # the rim catches an edge near it is uncertain by about a pixel's footprint (docs/model-recipe.md)
    prior_band: _bounded(float, ge=0, le=0.05) = 0.0
    # What calibration knows (model/geometry.py, from the stores' meta `cell_geometry`; a store without it trains
    # without both, which the run says once): sensor readings the cell's geometry rules out (behind the empty bin's
    # surface, nearer than the tallest item allows, each past plausible_margin) become holes for the network and its
    # prior; geometry_channels adds the empty bin's surface depth, floor mask, wall distance and ray direction as inputs.
    plausibility: bool = True
    plausible_margin: _bounded(float, ge=0, le=0.5) = 0.015  # m: the sensor's noise allowed past a bound
    geometry_channels: bool = False

    @model_validator(mode="before")
    @classmethod
    def _numbers_are_numbers(cls, data):
        """`epochs: true` in a cell config is not 1 (from_dict's own reading refuses it too)."""
        return refuse_non_numbers(cls.__name__, cls.__pydantic_fields__, data)

    def problems(self) -> list[str]:
        """What the trainer refuses beyond the schema: a backbone `model.network` does not have, a device
        name torch does not know. One line each, starting with training.FIELD."""
        from model.network import BACKBONES

        checks = [
            ("backbone", self.backbone in BACKBONES, f"one of {', '.join(BACKBONES)}"),
            ("device", self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
             "auto, cpu, cuda or cuda:N"),
            ("prior", self.prior == "none" or self.use_depth, "none with use_depth: false (the prior is made of sensor depth)"),
            ("prior_band", not self.prior_band or (self.prior in ("cup_world_residual", "cup_cross_residual")
                                                   and self.prior_band < self.cup_diameter / 2),
             "0 unless prior is cup_world_residual or cup_cross_residual, and under the cup's radius"),
        ]
        return [f"training.{name}: must be {want} (got {getattr(self, name)!r})"
                for name, ok, want in checks if not ok]

    @classmethod
    def from_dict(cls, data: dict | None) -> TrainConfig:
        """Settings a person wrote (a file, --set overrides): strictly typed, every problem a line of one
        ConfigError."""
        data = dict(data or {})
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known), key=str)
        if unknown:
            lines = [f"training.{k}: unknown key" for k in unknown]
            raise ConfigError("\n".join(lines))
        bad, clean = [], {}
        for k, v in data.items():
            try:
                clean[k] = _coerce(v, 0 if k in _OPTIONAL_INT and v is not None else known[k].default)
            except (TypeError, ValueError):
                bad.append(f"training.{k}: expected {_WANT.get(k, type(known[k].default).__name__)}, got {v!r}")
        if not bad:
            try:
                cfg = cls(**clean)
            except ValidationError as exc:
                bad = [_problem(e) for e in exc.errors()]
            else:
                bad = cfg.problems()
        if bad:
            raise ConfigError("\n".join(bad))
        return cfg

    def to_dict(self) -> dict:
        d = asdict(self)
        d["exclude_reasons"] = list(self.exclude_reasons)
        return d

    def replace(self, **changes) -> TrainConfig:
        return TrainConfig.from_dict({**self.to_dict(), **changes})


_WANT = {"pretrained": "a file path or null", "exclude_reasons": "a list of strings", "crop_px": "an integer or null"}
_OPTIONAL_INT = {"crop_px"}
_BOUND_WORDS = {"greater_than": (">", "gt"), "greater_than_equal": (">=", "ge"), "less_than": ("<", "lt"),
                "less_than_equal": ("<=", "le")}


def _problem(err: dict) -> str:
    """A pydantic error of a training setting as the trainer's message: training.FIELD: must be ... (got ...)."""
    name = ".".join(str(p) for p in err["loc"]) or "(settings)"
    ctx = err.get("ctx") or {}
    if err["type"] in _BOUND_WORDS:
        word, key = _BOUND_WORDS[err["type"]]
        bound = ctx[key]
        want = f"{word} {bound:g}" if isinstance(bound, float) else f"{word} {bound}"
    elif err["type"] == "literal_error":
        want = str(ctx.get("expected", "")).replace("'", "")
    elif err["type"] == "finite_number":
        want = "a finite number"
    else:
        want = err["msg"].removeprefix("Value error, ")
        want = want[0].lower() + want[1:] if want else want
        return f"training.{name}: {want} (got {err.get('input')!r})"
    return f"training.{name}: must be {want} (got {err.get('input')!r})"


def _coerce(v, default):
    if default is None:  # optional path
        return None if v is None else str(v)
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise TypeError
        return v
    if isinstance(default, int):
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError
        return v
    if isinstance(default, float):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError
        return float(v)
    if isinstance(default, tuple):
        if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
            raise TypeError
        return tuple(v)
    if not isinstance(v, str):
        raise TypeError
    return v


def load_train_config(path: str | Path | None, overrides: dict | None = None) -> TrainConfig:
    """A cell config (its `training:` section is used) or a file holding only training settings; YAML
    or JSON. None gives the defaults."""
    from settings.yaml_read import read_text, read_yaml  # the one bounded reader of what a person wrote

    data: dict = {}
    if path is not None:
        path = Path(path)
        if path.suffix == ".json":
            try:
                data = json.loads(read_text(path, "training settings file"))
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{path}: not valid JSON ({exc})") from None
        else:
            data = read_yaml(path, "training settings file") or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: the top level must be a mapping")
        if "training" in data or "cell" in data:
            data = data.get("training") or {}
    try:
        return TrainConfig.from_dict({**data, **(overrides or {})})
    except ConfigError as exc:
        if path is None:
            raise
        raise ConfigError("\n".join(f"{path}: {line}" for line in str(exc).splitlines())) from None


FIELDS = tuple(f.name for f in fields(TrainConfig))
