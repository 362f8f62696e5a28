"""The simulated pieces of a cell config (cell.config.Config): the simulated cell (one MuJoCo world under the
sim camera, arm and gripper), the instant test doubles, the bins and bin world, and the UR controller
emulator. The sim kinds' builders (`sim_drivers.config`) and the tools that simulate a cell's config build
them here; each piece gets its own section of the config.
"""

from __future__ import annotations

from drivers.config import URArmSection, URGripperSection
from drivers.registry import as_kind
from kinematics import build_robot
from sim_drivers.config import SimArmSection, SimGripperSection


def sim_bins(cfg) -> dict:
    """The bins of the simulated world: `bins.pick` is A, `bins.place` B."""
    from sim_drivers.scene import Bin
    return {"A": Bin("A", cfg.bins.pick.pose.matrix(), tuple(cfg.bins.pick.size)),
            "B": Bin("B", cfg.bins.place.pose.matrix(), tuple(cfg.bins.place.size))}


def bin_world(cfg):
    """The MuJoCo bin world of a config (no pile dropped yet)."""
    from sim_drivers.world import BinWorld
    return BinWorld.from_config(cfg.sim, sim_bins(cfg), cfg.gripper.cup_diameter / 2)


def build_sim_cell(cfg, width: int | None = None, height: int | None = None, robot=None):
    """The simulated cell of a config, with its first pile dropped (`width`/`height` override the camera's
    image size). The sim camera, arm and gripper get their own sections; an arm or gripper of another kind
    beside a simulated camera (the UR emulator's world) simulates with the fields it shares with the sim
    kind and the sim defaults."""
    from sim_drivers.sim_cell import build_sim_cell as sim_cell
    cell = sim_cell(cfg.camera, as_kind(SimArmSection, cfg.arm), as_kind(SimGripperSection, cfg.gripper), cfg.sim,
                    sim_bins(cfg), cfg.safety, robot if robot is not None else build_robot(cfg.robot),
                    serial=f"sim-{cfg.cell.id}", width=width, height=height)
    cell.config = cfg
    return cell


def build_instant_cell(cfg, robot, seed: int = 0, n_items: int = 12):
    """(camera, arm, gripper, reset_bins) of the instant test doubles, sharing one world."""
    from sim_drivers.instant import build_instant_cell as instant_cell
    return instant_cell(cfg.camera, cfg.arm, cfg.gripper, {"A": cfg.bins.pick, "B": cfg.bins.place}, robot,
                        seed=seed, n_items=n_items, vacuum_rise_s=cfg.sim.vacuum_rise_s)


def build_emulator(cfg=None, host: str = "127.0.0.1", holdoff: float | None = None,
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
    from sim_drivers.ur_emulator.bin_contact import BinContact

    a, g = as_kind(URArmSection, cfg.arm), as_kind(URGripperSection, cfg.gripper)
    world_model = make_world(world, float(cfg.bins.pick.pose.xyz[2]),
                             lambda: BinContact(build_sim_cell(cfg), cfg.gripper, cfg.sim))
    factory = read_ur_calibration(arm_calibration) if arm_calibration else robot_calibration(cfg.robot)
    arm = EmulatedArm(cfg.robot.model, factory, a.home_q, world_model, g.cup_diameter / 2,
                      g.compression, vacuum_rise_s=cfg.sim.vacuum_rise_s)
    wiring = VacuumWiring(g.valve_output, g.tool_output, g.vacuum_input, g.tool_input, g.vacuum_analog_input,
                          g.vacuum_analog_full_scale, g.seal_threshold, g.blowoff_output, g.valve_active_low,
                          g.vacuum_input_active_low)
    return emulator(arm, wiring, a.protective_stop_holdoff_s, host=host, holdoff=holdoff, time_scale=time_scale,
                    ports={"admin": a.emulator_port, **(ports or {})})
