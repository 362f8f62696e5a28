"""Builds the drivers a config names, each from its own config section. The loop never knows whether they
are real, simulated or replayed: `kind:` picks the implementation in the tables below, whose adapters
hand each driver its own section (`cfg.camera`, `cfg.arm`, `cfg.gripper`) and, passed explicitly, what
else it needs: the robot model, the simulated world the sim drivers share, the UR arm's connections.
A driver's module is imported only when its kind is named, so a missing SDK never breaks another kind.
"""

from __future__ import annotations

import contextlib
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

from cell.config import ARM_KINDS, CAMERA_KINDS, GRIPPER_KINDS, Config
from drivers.base import Arm, Camera, Gripper
from drivers.config import URArmSection
from kinematics import build_robot
from settings.base import Section
from sim_drivers.config import SimArmSection, SimGripperSection


class Parts:
    """What the drivers of one config share, each made once, on first use: the robot model, the simulated
    cell (one MuJoCo world under the sim camera, arm and gripper), the instant cell, the UR arm (whose
    connections the UR gripper uses)."""

    def __init__(self, cfg: Config, robot=None):
        self.cfg = cfg
        if robot is not None:
            self.robot = robot

    @cached_property
    def robot(self):
        return build_robot(self.cfg.robot)

    @cached_property
    def sim(self):
        return build_sim_cell(self.cfg, robot=self.robot)

    @cached_property
    def instant(self):
        return build_instant_cell(self.cfg, self.robot, seed=self.cfg.sim.seed)

    @cached_property
    def ur_arm(self):
        from drivers.ur import URArm
        return URArm.from_config(_as(URArmSection, self.cfg.arm), self.cfg.robot.tool_offset,
                                 robot_model=self.cfg.robot.model)


def _as(kind: type[Section], section: Section) -> Section:
    """`section` as a section of another kind: itself if it is one, else the fields the two kinds share with
    the rest at their defaults (the simulated world under the UR emulator's arm; a UR gripper beside an arm
    of another kind, on connections of its own)."""
    if isinstance(section, kind):
        return section
    shared = (set(kind.model_fields) & set(type(section).model_fields)) - {"kind"}
    (tag,) = typing.get_args(kind.model_fields["kind"].annotation)
    return kind(kind=tag, **{k: getattr(section, k) for k in shared})


# ------------------------------------------------------------------------------------------ adapters
def _realsense(p: Parts) -> Camera:
    from drivers.realsense import RealSenseCamera
    return RealSenseCamera.from_config(p.cfg.camera)


def _oak(p: Parts) -> Camera:
    from drivers.oak import OakCamera
    return OakCamera.from_config(p.cfg.camera)


def _replay_camera(p: Parts) -> Camera:
    from sim_drivers.replay import ReplayCamera
    return ReplayCamera.from_config(p.cfg.camera)


def _emulator_camera(p: Parts) -> Camera:
    from sim_drivers.ur_emulator.camera import EmulatorCamera
    return EmulatorCamera.from_config(p.cfg.camera, _as(URArmSection, p.cfg.arm))


def _replay_arm(p: Parts) -> Arm:
    from sim_drivers.replay import ReplayArm
    return ReplayArm.from_config(p.cfg.arm, p.robot, p.cfg.camera)  # the camera section names the store


def _ur_gripper(p: Parts) -> Gripper:
    from drivers.ur_gripper import URGripper
    return URGripper.from_config(p.cfg.gripper, arm=p.ur_arm)  # the arm's RTDE connections


def _replay_gripper(p: Parts) -> Gripper:
    from sim_drivers.replay import ReplayGripper
    return ReplayGripper.from_config(p.cfg.gripper, p.cfg.camera)


# kind -> adapter: the driver of that kind, built from its section (cell.config has the same kinds).
CAMERAS: dict[str, Callable[[Parts], Camera]] = {
    "sim": lambda p: p.sim.camera,
    "realsense": _realsense,
    "oak": _oak,
    "replay": _replay_camera,
    "instant": lambda p: p.instant[0],
    "ur_emulator": _emulator_camera,
}
ARMS: dict[str, Callable[[Parts], Arm]] = {
    "sim": lambda p: p.sim.arm,
    "ur": lambda p: p.ur_arm,
    "replay": _replay_arm,
    "instant": lambda p: p.instant[1],
}
GRIPPERS: dict[str, Callable[[Parts], Gripper]] = {
    "sim": lambda p: p.sim.gripper,
    "ur": _ur_gripper,
    "replay": _replay_gripper,
    "instant": lambda p: p.instant[2],
}
# arm kind -> the simulated operator who refills the pick bin (real cells: a person does).
RESETS: dict[str, Callable[[Parts], Callable[..., None]]] = {
    "sim": lambda p: p.sim.reset_bins,
    "instant": lambda p: p.instant[3],
}
assert (set(CAMERAS), set(ARMS), set(GRIPPERS)) == (set(CAMERA_KINDS), set(ARM_KINDS), set(GRIPPER_KINDS)), \
    "cell.hardware's tables and cell.config's kinds must name the same kinds"


@dataclass
class Hardware:
    camera: Camera
    arm: Arm
    gripper: Gripper
    # The simulated operator: refills `pick_bin` with fresh items (None on real cells, where a person does).
    reset_bins: Callable[..., None] | None = None
    sim: object | None = field(default=None, repr=False)

    def clock(self) -> float:
        """Now (s) on the cell's own clock, the time the cell itself spends: the simulated world's time where the
        cell is simulated (its motions, seal waits and camera reads advance it; `cell run` in sim is far from real
        time), else the host's monotonic clock (real cells, the UR emulator, instant and replayed cells, whose
        drivers take host time only). Only differences mean anything."""
        world = getattr(self.sim, "world", None)
        return float(world.time) if world is not None else time.monotonic()

    def connect(self) -> None:
        for dev in (self.camera, self.arm, self.gripper):
            dev.connect()

    def close(self) -> None:
        for dev in (self.gripper, self.arm, self.camera):
            with contextlib.suppress(Exception):  # closing must not hide the error that brought us here
                dev.close()


def build_hardware(cfg: Config, robot=None) -> Hardware:
    """The camera, arm and gripper `cfg` names (`robot`: the robot model, if already built)."""
    p = Parts(cfg, robot)
    camera = CAMERAS[cfg.camera.kind](p)
    arm = ARMS[cfg.arm.kind](p)
    gripper = GRIPPERS[cfg.gripper.kind](p)
    reset = RESETS[cfg.arm.kind](p) if cfg.arm.kind in RESETS else None
    return Hardware(camera, arm, gripper, reset, p.__dict__.get("sim"))


def build_camera(cfg: Config) -> Camera:
    return CAMERAS[cfg.camera.kind](Parts(cfg))


def build_arm(cfg: Config) -> Arm:
    return ARMS[cfg.arm.kind](Parts(cfg))


def build_gripper(cfg: Config) -> Gripper:
    return GRIPPERS[cfg.gripper.kind](Parts(cfg))


# -------------------------------------------------------------------- the simulated cell's pieces
def sim_bins(cfg: Config) -> dict:
    """The bins of the simulated world: `bins.pick` is A, `bins.place` B."""
    from sim_drivers.scene import Bin
    return {"A": Bin("A", cfg.bins.pick.pose.matrix(), tuple(cfg.bins.pick.size)),
            "B": Bin("B", cfg.bins.place.pose.matrix(), tuple(cfg.bins.place.size))}


def bin_world(cfg: Config):
    """The MuJoCo bin world of a config (no pile dropped yet)."""
    from sim_drivers.world import BinWorld
    return BinWorld.from_config(cfg.sim, sim_bins(cfg), cfg.gripper.cup_diameter / 2)


def build_sim_cell(cfg: Config, width: int | None = None, height: int | None = None, robot=None):
    """The simulated cell of a config, with its first pile dropped (`width`/`height` override the camera's
    image size). The sim camera, arm and gripper get their own sections; an arm or gripper of another kind
    beside a simulated camera (the UR emulator's world) simulates with the fields it shares with the sim
    kind and the sim defaults."""
    from sim_drivers.sim_cell import build_sim_cell as sim_cell
    cell = sim_cell(cfg.camera, _as(SimArmSection, cfg.arm), _as(SimGripperSection, cfg.gripper), cfg.sim,
                    sim_bins(cfg), cfg.safety, robot if robot is not None else build_robot(cfg.robot),
                    serial=f"sim-{cfg.cell.id}", width=width, height=height)
    cell.config = cfg
    return cell


def build_instant_cell(cfg: Config, robot, seed: int = 0, n_items: int = 12):
    """(camera, arm, gripper, reset_bins) of the instant test doubles, sharing one world."""
    from sim_drivers.instant import build_instant_cell as instant_cell
    return instant_cell(cfg.camera, cfg.arm, cfg.gripper, {"A": cfg.bins.pick, "B": cfg.bins.place}, robot,
                        seed=seed, n_items=n_items, vacuum_rise_s=cfg.sim.vacuum_rise_s)


# -------------------------------------------------------------------------------- the UR emulator
def build_emulator(cfg: Config | None = None, host: str = "127.0.0.1", holdoff: float | None = None,
                   time_scale: float = 1.0, world: str = "flat", ports: dict[str, int] | None = None,
                   arm_calibration: str | None = None):
    """The UR controller emulator of a config: its arm (robot model, calibration, home pose, the UR arm
    section's hold-off and admin port), the tool's vacuum wiring (the gripper section) and its `world`
    (`flat`: the pick bin's floor; `bins`: the config's simulated cell). Without a config, the defaults.
    `arm_calibration`: the emulated arm's own calibration.conf, its factory calibration, which the host
    need not know (default: the config's robot.calibration)."""
    from kinematics import read_ur_calibration, robot_calibration
    from sim_drivers.ur_emulator.app import build_emulator as emulator
    from sim_drivers.ur_emulator.app import make_world
    from sim_drivers.ur_emulator.arm import EmulatedArm
    from sim_drivers.ur_emulator.controller import VacuumWiring

    if cfg is None:
        return emulator(host=host, holdoff=holdoff, time_scale=time_scale, world=world, ports=ports)
    from drivers.config import URGripperSection
    from sim_drivers.ur_emulator.bin_contact import BinContact

    a, g = _as(URArmSection, cfg.arm), _as(URGripperSection, cfg.gripper)
    world_model = make_world(world, float(cfg.bins.pick.pose.xyz[2]),
                             lambda: BinContact(build_sim_cell(cfg), cfg.gripper, cfg.sim))
    factory = read_ur_calibration(arm_calibration) if arm_calibration else robot_calibration(cfg.robot)
    arm = EmulatedArm(cfg.robot.model, factory, a.home_q, world_model, g.cup_diameter / 2,
                      g.compression, vacuum_rise_s=cfg.sim.vacuum_rise_s)
    wiring = VacuumWiring(g.valve_output, g.tool_output, g.vacuum_input, g.tool_input, g.vacuum_analog_input,
                          g.vacuum_analog_full_scale, g.seal_threshold, g.blowoff_output)
    return emulator(arm, wiring, a.protective_stop_holdoff_s, host=host, holdoff=holdoff, time_scale=time_scale,
                    ports={"admin": a.emulator_port, **(ports or {})})
