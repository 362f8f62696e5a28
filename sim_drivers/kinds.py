"""The simulated kinds (sim, instant, replay and ur_emulator) and the simulated world's `sim:` section: each
kind's config section (sim_drivers.config) and its builder, registered in drivers.registry. A builder imports
its driver when it is called, so registering imports no MuJoCo; the drivers import their sections, this module
imports the drivers, and nothing imports this module but drivers.registry.load_driver_kinds.
"""

from __future__ import annotations

from drivers.config import URArmSection
from drivers.registry import as_kind, register, register_section
from sim_drivers.config import (
    EmulatorCameraSection,
    InstantArmSection,
    InstantCameraSection,
    InstantGripperSection,
    ReplayArmSection,
    ReplayCameraSection,
    ReplayGripperSection,
    SimArmSection,
    SimCameraSection,
    SimGripperSection,
    SimSection,
)


def _sim(p):
    """The simulated cell of a config, one MuJoCo world under the sim camera, arm and gripper."""
    def make():
        from sim_drivers.build import build_sim_cell
        return build_sim_cell(p.cfg, robot=p.robot)
    return p.shared("sim", make)


def _instant(p):
    """(camera, arm, gripper, reset_bins) of the instant test doubles, sharing one world."""
    def make():
        from sim_drivers.build import build_instant_cell
        return build_instant_cell(p.cfg, p.robot, seed=p.cfg.sim.seed)
    return p.shared("instant", make)


def _replay_camera(p):
    from sim_drivers.replay import ReplayCamera
    return ReplayCamera.from_config(p.cfg.camera)


def _emulator_camera(p):
    from sim_drivers.ur_emulator.camera import EmulatorCamera
    return EmulatorCamera.from_config(p.cfg.camera, as_kind(URArmSection, p.cfg.arm))


def _replay_arm(p):
    from sim_drivers.replay import ReplayArm
    return ReplayArm.from_config(p.cfg.arm, p.robot, p.cfg.camera)  # the camera section names the store


def _replay_gripper(p):
    from sim_drivers.replay import ReplayGripper
    return ReplayGripper.from_config(p.cfg.gripper, p.cfg.camera)


register("camera", "sim", SimCameraSection, lambda p: _sim(p).camera)
register("camera", "replay", ReplayCameraSection, _replay_camera)
register("camera", "instant", InstantCameraSection, lambda p: _instant(p)[0])
register("camera", "ur_emulator", EmulatorCameraSection, _emulator_camera)
register("arm", "sim", SimArmSection, lambda p: _sim(p).arm, reset=lambda p: _sim(p).reset_bins)
register("arm", "replay", ReplayArmSection, _replay_arm)
register("arm", "instant", InstantArmSection, lambda p: _instant(p)[1], reset=lambda p: _instant(p)[3])
register("gripper", "sim", SimGripperSection, lambda p: _sim(p).gripper)
register("gripper", "replay", ReplayGripperSection, _replay_gripper)
register("gripper", "instant", InstantGripperSection, lambda p: _instant(p)[2])
register_section("sim", SimSection)
