"""Builds the drivers a config names. The loop never knows whether they are real, simulated or replayed:
`kind:` picks the implementation, imported only when named so a missing SDK never breaks another kind."""

from __future__ import annotations

import contextlib
import importlib
from dataclasses import dataclass, field
from typing import Callable

from cell.config import Config
from drivers.base import Arm, Camera, Gripper

# kind -> "module:factory"; each factory takes the whole Config.
CAMERAS = {
    "realsense": "drivers.realsense:RealSenseCamera.from_config",
    "oak": "drivers.oak:OakCamera.from_config",
    "replay": "sim_drivers.replay:ReplayCamera.from_config",
    "ur_emulator": "sim_drivers.ur_emulator.camera:EmulatorCamera.from_config",
}
ARMS = {
    "ur": "drivers.ur:URArm.from_config",
    "replay": "sim_drivers.replay:ReplayArm.from_config",
}
GRIPPERS = {
    "ur": "drivers.ur:URGripper.from_config",
    "replay": "sim_drivers.replay:ReplayGripper.from_config",
}


def _resolve(spec: str) -> Callable:
    module, attr = spec.split(":")
    obj = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


@dataclass
class Hardware:
    camera: Camera
    arm: Arm
    gripper: Gripper
    # The simulated operator: refills `pick_bin` with fresh items (None on real cells, where a person does).
    reset_bins: Callable[..., None] | None = None
    sim: object | None = field(default=None, repr=False)

    def connect(self) -> None:
        for dev in (self.camera, self.arm, self.gripper):
            dev.connect()

    def close(self) -> None:
        for dev in (self.gripper, self.arm, self.camera):
            with contextlib.suppress(Exception):  # closing must not hide the error that brought us here
                dev.close()


def build_hardware(cfg: Config) -> Hardware:
    kinds = {cfg.camera.kind, cfg.arm.kind, cfg.gripper.kind}
    if "instant" in kinds:
        if kinds != {"instant"}:
            raise ValueError("camera, arm and gripper must all be 'instant' when one is")
        from cell.loop import build_robot
        from sim_drivers.instant import build_instant_cell
        camera, arm, gripper, reset = build_instant_cell(cfg, build_robot(cfg), seed=cfg.sim.seed)
        return Hardware(camera, arm, gripper, reset)
    sim = None
    if "sim" in (cfg.camera.kind, cfg.arm.kind, cfg.gripper.kind):
        from sim_drivers.sim_cell import build_sim_cell
        sim = build_sim_cell(cfg)

    def pick(kind: str, table: dict[str, str], sim_attr: str):
        if kind == "sim":
            return getattr(sim, sim_attr)
        return _resolve(table[kind])(cfg)

    camera = pick(cfg.camera.kind, CAMERAS, "camera")
    arm = pick(cfg.arm.kind, ARMS, "arm")
    if cfg.gripper.kind == "ur" and cfg.arm.kind == "ur":
        gripper = _resolve(GRIPPERS["ur"])(cfg, arm=arm)  # shares the arm's RTDE connections
    else:
        gripper = pick(cfg.gripper.kind, GRIPPERS, "gripper")
    reset = sim.reset_bins if sim is not None and cfg.arm.kind == "sim" else None
    return Hardware(camera, arm, gripper, reset, sim)


def build_camera(cfg: Config) -> Camera:
    if cfg.camera.kind == "sim":
        from sim_drivers.sim_cell import build_sim_cell
        return build_sim_cell(cfg).camera
    return _resolve(CAMERAS[cfg.camera.kind])(cfg)
