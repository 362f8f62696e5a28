"""Valve and vacuum-switch polarity (issue 25, 8): a valve that opens on a low output and a switch that reads low
at seal, configured in gripper:, through the real ur_rtde client and an emulator wired the same way."""

import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("rtde_control")

from conftest import emulator_fixtures, sim_ur_dict  # noqa: E402
from drivers.ur import build_ur  # noqa: E402


@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    path: Path = tmp_path_factory.mktemp("cfg") / "ur.yaml"
    d = sim_ur_dict(path.parent / "data")
    d["gripper"].update(valve_active_low=True, vacuum_input_active_low=True, blowoff_output=None)
    path.write_text(yaml.safe_dump(d))
    return path


cfg, emu = emulator_fixtures(time_scale=2.0)


def test_inverted_io_polarity_reads_as_configured(emu, cfg):
    arm, grip = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    arm.connect()
    try:
        out_bit = 1 << (16 + cfg.gripper.valve_output)
        grip.vacuum_off()
        st = emu.admin("status")
        assert not st["valve"] and not grip.valve_open()
        assert arm.connection.receive.getActualDigitalOutputBits() & out_bit  # closed: its output high
        assert not grip.has_seal()  # the switch's input is high with no seal: no seal, the other way round
        assert arm.connection.receive.getDigitalInState(16 + cfg.gripper.vacuum_input)
        grip.vacuum_on()
        st = emu.admin("status")
        assert st["valve"] and grip.valve_open()
        assert not arm.connection.receive.getActualDigitalOutputBits() & out_bit
        emu.admin("vacuum_switch", stuck="low")  # the input held low: a seal, on this switch
        time.sleep(0.05)
        assert grip.has_seal()
        emu.admin("vacuum_switch", stuck=None)
        time.sleep(0.05)
        assert not grip.has_seal()
        grip.vacuum_off()
        assert not emu.admin("status")["valve"]
    finally:
        arm.close()
