"""A held item's mass in the UR's payload, through the real ur_rtde client and the emulator (issue 25, 4): set
while the item is held, set again on the program a recover uploads, and back to the tool's after the release."""

import time

import pytest

pytest.importorskip("rtde_control")

from conftest import emulator_fixtures, sim_ur_cfg_path  # noqa: E402
from drivers.ur import build_ur  # noqa: E402

cfg_path = sim_ur_cfg_path()
cfg, emu = emulator_fixtures(time_scale=2.0)


def test_a_held_items_mass_is_in_the_payload_until_it_is_released(emu, cfg):
    arm, _ = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    tool = cfg.arm.payload_kg
    arm.connect()
    try:
        assert emu.admin("status")["payload"] == pytest.approx(tool)
        arm.hold_mass(0.3)
        assert emu.admin("status")["payload"] == pytest.approx(tool + 0.3)
        emu.admin("protective_stop")  # the new program starts with the installation's payload: set ours again
        time.sleep(0.05)
        arm.recover()
        assert emu.admin("status")["payload"] == pytest.approx(tool + 0.3)
        arm.hold_mass(0.0)
        assert emu.admin("status")["payload"] == pytest.approx(tool)
    finally:
        arm.close()
