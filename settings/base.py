"""What every config section is made of: a frozen pydantic model that refuses unknown keys and non-finite
numbers, bounded number types named after what they bound, paths without NUL, and `Pose`.

The bounds keep arrays and loops sized by a config small (a focal length of 1e300 px or a billion items
would otherwise reach numpy); each is named here so a message can say which limit a value broke.
"""

from __future__ import annotations

import types
from pathlib import Path
from typing import Annotated, Any, Union, get_args, get_origin

import numpy as np
from pydantic import AfterValidator, AliasChoices, BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic.fields import FieldInfo
from pydantic_core import InitErrorDetails, PydanticCustomError

MAX_COORD_M = 100.0  # |x| of any position or size in the base frame (m): a cell is a few metres across
MAX_ANGLE_RAD = 6.2832  # |angle| of rpy, joint angles and rotation vectors: 2 pi, rounded up
MAX_SEED = 2**32 - 1  # seeds are non-negative (numpy refuses negative ones) and fit every RNG

# extra="forbid": a typo is an error, not a silently ignored setting. allow_inf_nan=False: NaN or an
# infinity in any float field (poses, intrinsics, bins, limits, filter options, training settings) is an
# error naming its dotted path, never a value that reaches numpy.
SECTION_CONFIG = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _expects_number(tp: Any) -> bool:
    """Whether a field of type `tp` holds a number (int or float, possibly bounded or optional) and nothing else."""
    if get_origin(tp) is Annotated:
        return _expects_number(get_args(tp)[0])
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return bool(args) and all(_expects_number(a) for a in args)
    return tp in (int, float)


def number_misfit(tp: Any, value: Any) -> tuple[tuple, str] | None:
    """Where in `value` (a location under it) and why it is no number where the type `tp` expects one: a boolean
    or a string (pydantic's lax mode reads `true` as 1 and "90" as 90), looking into tuples and lists; None if
    nothing is."""
    origin = get_origin(tp)
    if origin is Annotated:
        return number_misfit(get_args(tp)[0], value)
    if value is None:
        return None
    if _expects_number(tp):
        if isinstance(value, (bool, str)):
            return (), f"must be a number, not {'a boolean' if isinstance(value, bool) else 'a string'}"
        return None
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return number_misfit(args[0], value) if len(args) == 1 else None
    if origin in (tuple, list) and isinstance(value, (list, tuple)):
        args = get_args(tp)
        fixed = origin is tuple and not (len(args) == 2 and args[1] is Ellipsis)
        for i, item in enumerate(value):
            if fixed and i >= len(args):
                return None  # the length is pydantic's to refuse
            found = number_misfit(args[i] if fixed else args[0], item) if args else None
            if found:
                return (i, *found[0]), found[1]
    return None


def refuse_non_numbers(title: str, fields: dict[str, FieldInfo], data: Any) -> Any:
    """`data` (a section's input) unchanged, or a ValidationError locating each value of a number field that is
    no number. A `mode="before"` model validator: pydantic nests the locations under the section's."""
    if not isinstance(data, dict):
        return data
    errors = []
    for name, field in fields.items():
        alias = field.validation_alias
        keys = [c for c in alias.choices if isinstance(c, str)] if isinstance(alias, AliasChoices) else [name]
        for key in keys:
            found = number_misfit(field.annotation, data.get(key)) if key in data else None
            if found:
                loc, why = found
                value = data[key]
                for i in loc:
                    value = value[i]
                errors.append(InitErrorDetails(type=PydanticCustomError("number_type", why), loc=(key, *loc),
                                               input=value))
    if errors:
        raise ValidationError.from_exception_data(title, errors)
    return data


class Section(BaseModel):
    model_config = SECTION_CONFIG

    @model_validator(mode="before")
    @classmethod
    def _numbers_are_numbers(cls, data: Any) -> Any:
        """A number field takes numbers only: `every: true` is not 1 (strict where pydantic's lax mode coerces)."""
        return refuse_non_numbers(cls.__name__, cls.model_fields, data)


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
JointAngles = tuple[Angle, Angle, Angle, Angle, Angle, Angle]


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
