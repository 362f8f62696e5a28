"""The driver kinds a cell knows: for each role (camera, arm, gripper) and `kind:` name, the config section
of that driver and its builder, registered by the package that owns the driver (like LeRobot's
`register_subclass`): `drivers.kinds` registers realsense, oak and ur, `sim_drivers.kinds` sim, instant,
replay and ur_emulator, each kind with its section from the package's config module. The cell's config
and hardware modules read only this table, so they import no driver, real or simulated, and validating a
config imports no SDK.

A builder takes the shared parts of one config (`cell.hardware.Parts`: the config, the robot model, and
`shared(key, make)` for what several drivers of one cell share) and returns the driver, importing its
module only then, so a missing SDK never breaks another kind.
"""

from __future__ import annotations

import importlib
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

ROLES = ("camera", "arm", "gripper")
# The packages whose import registers the kinds a cell knows (load_driver_kinds), in this order; one that is
# not installed is left out, with its kinds.
DRIVER_PACKAGES = ("drivers.kinds", "sim_drivers.kinds")


@dataclass(frozen=True)
class DriverKind:
    section: type  # the config section of this kind (a pydantic model whose `kind` is Literal[kind])
    build: Callable[[Any], Any]  # (Parts) -> the driver
    reset: Callable[[Any], Callable[..., None]] | None = None  # arms: (Parts) -> the simulated operator, if any


_KINDS: dict[str, dict[str, DriverKind]] = {role: {} for role in ROLES}
_SECTIONS: dict[str, type] = {}  # top-level config sections a driver package owns (sim: the simulated world)


def register(role: str, kind: str, section: type, builder: Callable[[Any], Any], *,
             reset: Callable[[Any], Callable[..., None]] | None = None) -> None:
    """`kind` of `role` is validated by `section` and built by `builder`; `reset` (arms only): the simulated
    operator who refills the pick bin (real cells: a person does)."""
    if role not in _KINDS:
        raise ValueError(f"unknown driver role {role!r} (roles: {', '.join(ROLES)})")
    if typing.get_args(section.model_fields["kind"].annotation) != (kind,):
        raise ValueError(f"{section.__name__}.kind must be Literal[{kind!r}] to register it as {role} kind {kind!r}")
    if reset is not None and role != "arm":
        raise ValueError("only an arm kind has a simulated operator (reset)")
    _KINDS[role][kind] = DriverKind(section, builder, reset)


def register_section(name: str, section: type) -> None:
    """A top-level config section a driver package owns (`sim:`, the simulated world)."""
    _SECTIONS[name] = section


def load_driver_kinds() -> None:
    """Imports the driver packages by name (DRIVER_PACKAGES), which registers their kinds; one that is not
    installed is skipped, an error inside an installed one is raised."""
    for name in DRIVER_PACKAGES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not (name == exc.name or name.startswith(exc.name + ".")):
                raise  # not the package itself that is missing: something it needs


def kinds(role: str) -> dict[str, DriverKind]:
    """kind -> DriverKind of `role`, in registration order."""
    load_driver_kinds()
    return dict(_KINDS[role])


def sections(role: str) -> dict[str, type]:
    """kind -> config section of `role`, in registration order."""
    return {kind: k.section for kind, k in kinds(role).items()}


def section(name: str) -> type | None:
    """The top-level section `name` a driver package registered, or None."""
    load_driver_kinds()
    return _SECTIONS.get(name)


def as_kind(kind: type, section: Any) -> Any:
    """`section` as a section of another kind: itself if it is one, else the fields the two kinds share with
    the rest at their defaults (the simulated world under the UR emulator's arm; a UR gripper beside an arm
    of another kind, on connections of its own)."""
    if isinstance(section, kind):
        return section
    shared = (set(kind.model_fields) & set(type(section).model_fields)) - {"kind"}
    (tag,) = typing.get_args(kind.model_fields["kind"].annotation)
    return kind(kind=tag, **{k: getattr(section, k) for k in shared})
