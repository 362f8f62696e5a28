"""The item library: YAML descriptions of the things the sim drops into its bins.

A library file holds `items:`, a list of item types. Each type says how to draw random instances:

```yaml
items:
  - name: cereal_box            # unique within the files loaded together
    shape: box                  # box | cylinder | bottle | sphere | ellipsoid | clamshell | mesh
    size: [[0.05, 0.08], [0.10, 0.16], [0.03, 0.05]]   # box/clamshell/ellipsoid: full x, y, z extents (m)
    # radius: [0.02, 0.04]      # cylinder/bottle/sphere (m);  height: [...] cylinder/bottle (m)
    # mesh: meshes/duck.obj     # mesh: a file (STL/OBJ, relative to this YAML); MuJoCo collides its convex hull
    # scale: [0.8, 1.2]         # mesh: uniform scale
    mass: [0.2, 0.5]            # kg
    colours: [[0.8, 0.2, 0.1], [0.1, 0.3, 0.7]]        # RGB 0..1, one picked per instance
    alpha: 1.0                  # rendered opacity (default 0.3 for transparent items, else 1)
    texture: {kind: stripes, colour: [1, 1, 1], scale: 0.02}   # optional: checker | stripes | label
    optical: diffuse            # diffuse | shiny | transparent | mirror: what the depth sensor sees
    suction: {seal_prob: 0.95, leak: 0.0}   # seal odds on a flat level patch; leak = porosity 0..1
    friction: 0.5                # sliding friction (MuJoCo takes the larger of two touching surfaces)
    weight: 1.0                 # relative frequency when drawing a bin's contents
```

A number may stand for a range `[lo, hi]` with lo == hi. Bad files raise `ItemLibraryError` naming the
file and the dotted path of each bad field (e.g. `consumer.yaml: items.3.size: ...`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from settings.base import refuse_non_numbers
from settings.errors import ConfigError
from settings.yaml_read import read_yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
OPTICAL_CLASSES = ("diffuse", "shiny", "transparent", "mirror")
Range = tuple[float, float]
RGB = tuple[float, float, float]


class ItemLibraryError(ConfigError):
    """An item library file that cannot be used; the message names the file and the field."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    @model_validator(mode="before")
    @classmethod
    def _numbers_are_numbers(cls, data):
        return refuse_non_numbers(cls.__name__, cls.model_fields, data)  # `weight: true` is not 1 kg


def _as_range(v):
    if isinstance(v, (int, float)):
        return (float(v), float(v))
    return v


def _check_range(v: Range, positive: bool = True) -> Range:
    lo, hi = v
    if lo > hi:
        raise ValueError(f"range must be [lo, hi] with lo <= hi, got [{lo}, {hi}]")
    if positive and lo <= 0:
        raise ValueError(f"must be > 0, got {lo}")
    return v


class TextureSpec(_Spec):
    kind: Literal["checker", "stripes", "label"]
    colour: RGB = (1.0, 1.0, 1.0)
    scale: float = Field(default=0.02, gt=0)  # m: checker square, stripe width or label band height

    @field_validator("colour")
    @classmethod
    def _unit(cls, v: RGB) -> RGB:
        if not all(0.0 <= c <= 1.0 for c in v):
            raise ValueError("colour components must be in 0..1")
        return v


class SuctionSpec(_Spec):
    seal_prob: float = Field(default=0.95, ge=0, le=1)  # seal odds on a flat, level, single-item patch
    leak: float = Field(default=0.0, ge=0, le=1)  # porosity: the fraction of vacuum lost through the skin


class ItemType(_Spec):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    shape: Literal["box", "cylinder", "bottle", "sphere", "ellipsoid", "clamshell", "mesh"]
    size: tuple[Range, Range, Range] | None = None
    radius: Range | None = None
    height: Range | None = None
    mesh: Path | None = None
    scale: Range = (1.0, 1.0)
    mass: Range
    colours: list[RGB] = Field(min_length=1)
    alpha: float | None = Field(default=None, gt=0, le=1)
    texture: TextureSpec | None = None
    optical: Literal["diffuse", "shiny", "transparent", "mirror"] = "diffuse"
    suction: SuctionSpec = SuctionSpec()
    friction: float = Field(default=0.5, gt=0, le=5)
    weight: float = Field(default=1.0, gt=0)

    @field_validator("radius", "height", "scale", "mass", mode="before")
    @classmethod
    def _scalar_range(cls, v):
        return _as_range(v)

    @field_validator("size", mode="before")
    @classmethod
    def _size_ranges(cls, v):
        return [_as_range(x) for x in v] if isinstance(v, (list, tuple)) else v

    @field_validator("radius", "height", "scale", "mass")
    @classmethod
    def _ranges_ok(cls, v):
        return None if v is None else _check_range(v)

    @field_validator("size")
    @classmethod
    def _size_ok(cls, v):
        return None if v is None else tuple(_check_range(r) for r in v)

    @field_validator("colours")
    @classmethod
    def _colours_ok(cls, v):
        for c in v:
            if not all(0.0 <= x <= 1.0 for x in c):
                raise ValueError(f"colour components must be in 0..1, got {list(c)}")
        return v

    @model_validator(mode="after")
    def _shape_params(self) -> ItemType:
        need = {"box": ("size",), "clamshell": ("size",), "ellipsoid": ("size",), "sphere": ("radius",),
                "cylinder": ("radius", "height"), "bottle": ("radius", "height"), "mesh": ("mesh",)}[self.shape]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise ValueError(f"shape {self.shape!r} needs {' and '.join(missing)}")
        extra = [k for k in ("size", "radius", "height", "mesh") if k not in need and getattr(self, k) is not None]
        if extra:
            raise ValueError(f"shape {self.shape!r} does not take {', '.join(extra)}")
        return self

    @property
    def render_alpha(self) -> float:
        return self.alpha if self.alpha is not None else (0.3 if self.optical == "transparent" else 1.0)


class ItemLibrary(_Spec):
    items: list[ItemType] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique(self) -> ItemLibrary:
        names = [t.name for t in self.items]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"item names must be unique, repeated: {', '.join(dup)}")
        return self


def _describe(err) -> str:
    path = ".".join(str(p) for p in err["loc"]) or "(top level)"
    if err["type"] == "extra_forbidden":
        return f"{path}: unknown key"
    if err["type"] == "missing":
        return f"{path}: required field is missing"
    got = err.get("input")
    shown = "" if isinstance(got, dict) or got is None else f" (got {got!r})"
    return f"{path}: {err['msg'].removeprefix('Value error, ')}{shown}"


def resolve_library_path(path: str | Path) -> Path:
    """A library path as the user typed it (relative to the current directory); a relative path that
    is not there is also looked up from the repository root, so the shipped `config/items/*.yaml`
    work from anywhere."""
    p = Path(path).expanduser()
    if not p.is_absolute() and not p.exists() and (REPO_ROOT / p).exists():
        return REPO_ROOT / p
    return p


def load_library_file(path: str | Path) -> list[ItemType]:
    p = resolve_library_path(path)
    if not p.exists() and not p.is_symlink():
        raise ItemLibraryError(f"{path}: no such item library file")
    try:  # bounded: regular files only, a size limit, no aliases
        data = read_yaml(p, "item library file")
    except ConfigError as exc:
        raise ItemLibraryError(str(exc)) from None
    if not isinstance(data, dict):
        raise ItemLibraryError(f"{p}: the top level must be a mapping with an `items:` list")
    try:
        lib = ItemLibrary.model_validate(data)
    except ValidationError as exc:
        raise ItemLibraryError("\n".join(f"{p}: {_describe(e)}" for e in exc.errors())) from None  # one line a problem
    out = []
    for i, t in enumerate(lib.items):
        if t.mesh is not None:
            mesh = t.mesh if t.mesh.is_absolute() else (p.parent / t.mesh)
            if not mesh.is_file():
                raise ItemLibraryError(f"{p}: items.{i}.mesh: no such mesh file {mesh}")
            if mesh.suffix.lower() not in (".stl", ".obj", ".msh"):
                raise ItemLibraryError(f"{p}: items.{i}.mesh: MuJoCo reads .stl, .obj or .msh, got {mesh.name}")
            t = t.model_copy(update={"mesh": mesh.resolve()})
        out.append(t)
    return out


def load_library(paths: list[str | Path]) -> list[ItemType]:
    """All item types of several files, in order; names must be unique across them."""
    types: list[ItemType] = []
    for path in paths:
        for t in load_library_file(path):
            if any(t.name == o.name for o in types):
                raise ItemLibraryError(f"{path}: item name {t.name!r} is already defined by an earlier file")
            types.append(t)
    if not types:
        raise ItemLibraryError("sim.items: no item library files given")
    return types


# ----------------------------------------------------------------------------------------- instances
@dataclass
class GeomSpec:
    """One MuJoCo geom of an item, in the item body's frame."""

    type: str  # box | cylinder | sphere | ellipsoid | mesh (MuJoCo geom type names)
    size: tuple[float, float, float]  # MuJoCo's half sizes / radii
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    volume: float = 0.0  # m^3, to share the item's mass between its geoms


@dataclass
class ItemInstance:
    """One concrete item in the world (an instance of an ItemType)."""

    index: int
    name: str  # e.g. cereal_box_3
    type: ItemType
    geoms: list[GeomSpec]
    mass: float
    colour: RGB
    mesh_scale: float = 1.0
    radius: float = 0.0  # bounding radius (m)
    extents: tuple[float, float, float] = (0.0, 0.0, 0.0)  # half extents along the body axes (m)
    body_id: int = -1  # filled when the world compiles
    geom_ids: list[int] = field(default_factory=list)

    @property
    def optical(self) -> str:
        return self.type.optical


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(r[0]) if r[0] == r[1] else float(rng.uniform(r[0], r[1]))


def sample_item(t: ItemType, index: int, rng: np.random.Generator) -> ItemInstance:
    """Draw one instance of `t`: its dimensions, mass and colour."""
    geoms: list[GeomSpec] = []
    scale = 1.0
    if t.shape in ("box", "ellipsoid", "clamshell"):
        sx, sy, sz = (_u(rng, r) for r in t.size)
        if t.shape == "box":
            geoms.append(GeomSpec("box", (sx / 2, sy / 2, sz / 2), volume=sx * sy * sz))
        elif t.shape == "ellipsoid":
            geoms.append(GeomSpec("ellipsoid", (sx / 2, sy / 2, sz / 2), volume=np.pi / 6 * sx * sy * sz))
        else:  # a tray with a smaller lid on top: a step edge around a flat top, like a clamshell pack
            hb, hl = 0.6 * sz, 0.4 * sz
            geoms.append(GeomSpec("box", (sx / 2, sy / 2, hb / 2), (0, 0, -sz / 2 + hb / 2), sx * sy * hb))
            geoms.append(GeomSpec("box", (0.42 * sx, 0.42 * sy, hl / 2), (0, 0, sz / 2 - hl / 2),
                                  0.7 * sx * sy * hl))
        ext = (sx / 2, sy / 2, sz / 2)
    elif t.shape == "sphere":
        r = _u(rng, t.radius)
        geoms.append(GeomSpec("sphere", (r, r, r), volume=4 / 3 * np.pi * r**3))
        ext = (r, r, r)
    elif t.shape == "cylinder":
        r, h = _u(rng, t.radius), _u(rng, t.height)
        geoms.append(GeomSpec("cylinder", (r, h / 2, 0.0), volume=np.pi * r * r * h))
        ext = (r, r, h / 2)
    elif t.shape == "bottle":  # body, rounded shoulder, neck
        r, h = _u(rng, t.radius), _u(rng, t.height)
        hb, hs, hn, rn = 0.62 * h, 0.14 * h, 0.24 * h, 0.38 * r
        zb = -h / 2 + hb / 2
        geoms.append(GeomSpec("cylinder", (r, hb / 2, 0.0), (0, 0, zb), np.pi * r * r * hb))
        geoms.append(GeomSpec("ellipsoid", (r, r, hs), (0, 0, -h / 2 + hb), 2 / 3 * np.pi * r * r * hs))
        geoms.append(GeomSpec("cylinder", (rn, hn / 2, 0.0), (0, 0, h / 2 - hn / 2), np.pi * rn * rn * hn))
        ext = (r, r, h / 2)
    else:  # mesh: the compiled mesh's size is only known to MuJoCo; the world fills radius later
        scale = _u(rng, t.scale)
        geoms.append(GeomSpec("mesh", (0.0, 0.0, 0.0), volume=1.0))
        ext = (0.05 * scale,) * 3  # placeholder until compiled
    colour = tuple(float(c) for c in t.colours[int(rng.integers(len(t.colours)))])
    return ItemInstance(index=index, name=f"{t.name}_{index}", type=t, geoms=geoms, mass=_u(rng, t.mass),
                        colour=colour, mesh_scale=scale, radius=float(np.linalg.norm(ext)), extents=ext)


def sample_items(types: list[ItemType], n: int, rng: np.random.Generator) -> list[ItemInstance]:
    """`n` instances, types drawn with their `weight`s."""
    w = np.array([t.weight for t in types], dtype=float)
    picks = rng.choice(len(types), size=n, p=w / w.sum())
    return [sample_item(types[k], i, rng) for i, k in enumerate(picks)]
