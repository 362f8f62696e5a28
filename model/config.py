"""Training settings: the `training:` section of a cell config, read without `cell`.

`TrainConfig` has exactly the fields of `cell.config.TrainingSection` (a test keeps them in step), so a
cell's YAML can be handed to `python -m model.train --config FILE` directly. A bad value raises
`ConfigError` naming `training.FIELD`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from model.network import BACKBONES


class ConfigError(ValueError):
    """A bad training setting; the message names it as training.FIELD."""


@dataclass(frozen=True)
class TrainConfig:
    retrain_every: int = 500  # (daemon) new records between retrainings
    enabled: bool = True  # (daemon) retrain at all
    command: tuple[str, ...] | None = None  # (daemon) the retraining command line, if not model.train
    retrain_threads: int = 0  # (daemon) the trainer's CPU threads; 0: all cores but one, kept for the pick loop
    retrain_nice: int = 10  # (daemon) the trainer's niceness (0-19), so the pick loop comes first
    backbone: str = "small"  # small | resnet18 | resnet34 | resnet50 | resnet101
    image_size: int = 64  # training width (px); the height keeps the camera's aspect ratio
    epochs: int = 20
    batch_size: int = 32
    lr: float = 1e-3
    loss: str = "mdbp"  # mdbp | lldbp
    use_depth: bool = True  # False: the RGB-only variant
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    pretrained: str | None = None  # local backbone weights file (torchvision R-CNN or ResNet state dict)
    weight_decay: float = 1e-4
    lambda_pos: float = 1.0  # weight of successful picks in J_Z (and LL-DbP)
    lambda_neg: float = 1.0  # weight of failed picks
    lambda_v: float = 1.0  # M-DbP: weight of J_V
    nll_beta: float = 0.5  # LL-DbP: beta-NLL exponent (0 = plain Gaussian NLL)
    warmup_epochs: int = 0  # LL-DbP: epochs of J_Z alone before the likelihood
    depth_scale: float = 0.1  # m: the network's output unit (see model/network.py)
    input_skip: bool = True  # feed the normalised inputs to the full-resolution convs too (sharp edges)
    augment: bool = True  # flips (g moves along) and colour jitter
    jitter: float = 0.2  # colour jitter strength
    grad_clip: float = 1.0  # max gradient norm (0: off)
    num_workers: int = 2  # data loader processes (also used to fill the in-memory cache)
    cache: str = "auto"  # auto | always | never: keep decoded frames in memory (auto: if under cache_max_mb)
    cache_max_mb: int = 2048
    eval_every: int = 1  # epochs between test-split evaluations
    seed: int = 0
    min_train: int = 16  # fewer usable train pokes than this is an error (exit status 3)
    exclude_reasons: tuple[str, ...] = ("travel_limit", "timeout")  # stops that touched nothing
    amp: bool = True  # bf16 autocast on CUDA (ignored on CPU)

    def __post_init__(self):
        checks = [
            ("backbone", self.backbone in BACKBONES, f"one of {', '.join(BACKBONES)}"),
            ("loss", self.loss in ("mdbp", "lldbp"), "mdbp or lldbp"),
            ("cache", self.cache in ("auto", "always", "never"), "auto, always or never"),
            ("device", self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
             "auto, cpu, cuda or cuda:N"),
            ("image_size", 16 <= self.image_size <= 1024, "between 16 and 1024"),
            ("epochs", self.epochs >= 1, ">= 1"), ("batch_size", self.batch_size >= 1, ">= 1"),
            ("retrain_every", self.retrain_every >= 1, ">= 1"),
            ("retrain_threads", self.retrain_threads >= 0, ">= 0"),
            ("retrain_nice", 0 <= self.retrain_nice <= 19, "between 0 and 19"),
            ("lr", self.lr > 0, "> 0"), ("weight_decay", self.weight_decay >= 0, ">= 0"),
            ("lambda_pos", self.lambda_pos >= 0, ">= 0"), ("lambda_neg", self.lambda_neg >= 0, ">= 0"),
            ("lambda_v", self.lambda_v >= 0, ">= 0"), ("nll_beta", 0 <= self.nll_beta <= 1, "between 0 and 1"),
            ("warmup_epochs", self.warmup_epochs >= 0, ">= 0"), ("depth_scale", self.depth_scale > 0, "> 0"),
            ("jitter", 0 <= self.jitter < 1, "in [0, 1)"), ("grad_clip", self.grad_clip >= 0, ">= 0"),
            ("num_workers", self.num_workers >= 0, ">= 0"), ("cache_max_mb", self.cache_max_mb >= 0, ">= 0"),
            ("eval_every", self.eval_every >= 1, ">= 1"), ("min_train", self.min_train >= 1, ">= 1"),
        ]
        bad = [f"training.{name}: must be {want} (got {getattr(self, name)!r})" for name, ok, want in checks if not ok]
        if bad:
            raise ConfigError("invalid training settings\n  " + "\n  ".join(bad))

    @classmethod
    def from_dict(cls, data: dict | None) -> "TrainConfig":
        data = dict(data or {})
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError("invalid training settings\n  " + "\n  ".join(f"training.{k}: unknown key" for k in unknown))
        bad, clean = [], {}
        for k, v in data.items():
            default = known[k].default
            try:
                clean[k] = _coerce(v, ()) if k == "command" and v is not None else _coerce(v, default)
            except (TypeError, ValueError):
                want = _WANT.get(k, type(default).__name__)
                bad.append(f"training.{k}: expected {want}, got {v!r}")
        if bad:
            raise ConfigError("invalid training settings\n  " + "\n  ".join(bad))
        return cls(**clean)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["exclude_reasons"] = list(self.exclude_reasons)
        d["command"] = None if self.command is None else list(self.command)
        return d

    def replace(self, **changes) -> "TrainConfig":
        return TrainConfig.from_dict({**self.to_dict(), **changes})


_WANT = {"command": "a list of strings or null", "pretrained": "a file path or null",
         "exclude_reasons": "a list of strings"}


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
    data: dict = {}
    if path is not None:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from None
        if path.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml  # the project's YAML reader; only needed when a YAML file is given

            try:
                data = yaml.safe_load(text) or {}
            except yaml.YAMLError as exc:
                raise ConfigError(f"{path}: not valid YAML ({exc})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: the top level must be a mapping")
        if "training" in data or "cell" in data:
            data = data.get("training") or {}
    return TrainConfig.from_dict({**data, **(overrides or {})})


FIELDS = tuple(f.name for f in fields(TrainConfig))
