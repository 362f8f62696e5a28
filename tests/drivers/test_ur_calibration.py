"""The robot's own kinematic calibration, read from the controller's primary interface (port 30001) by
`cell arm calibration`, as the UR ROS 2 driver's calibration tool reads it.

The emulated controller has a factory calibration that the host does not know (`--arm-calibration`). Host
FK on the nominal model is millimetres off the controller's own FK until the file the command writes is
named as `robot.calibration`. After that the two agree to well under a micrometre."""

import socket
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivers.base import DriverError
from drivers.ur_primary import KinematicsInfo, kinematics_from_message, robot_state_message
from kinematics import UR_DH, calibration_deltas, format_ur_calibration, load_robot, read_ur_calibration

CELL = [sys.executable, "-m", "cell.cli"]

# A factory calibration of the size real arms have: tenths of a millimetre and of a milliradian.
FACTORY = {
    "delta_theta": [1.2e-4, -3.1e-4, 2.2e-4, 4.0e-5, -1.5e-4, 0.0],
    "delta_a": [2.0e-5, 4.1e-4, -3.5e-4, 0.0, 0.0, 0.0],
    "delta_d": [1.5e-4, 0.0, 0.0, -2.2e-4, 1.1e-4, 0.0],
    "delta_alpha": [-2.0e-4, 1.0e-4, 0.0, 3.0e-4, -1.0e-4, 0.0],
}


def test_a_formatted_calibration_reads_back_exactly(tmp_path):
    path = tmp_path / "calibration.conf"
    path.write_text(format_ur_calibration(FACTORY, "a comment\nover two lines"))
    assert read_ur_calibration(path) == FACTORY


def test_deltas_from_the_controllers_dh_parameters():
    dh = UR_DH["ur5e"].with_calibration(FACTORY)
    got = calibration_deltas("ur5e", dh.theta, dh.a, dh.d, dh.alpha)
    for k, v in FACTORY.items():
        np.testing.assert_allclose(got[k], v, atol=1e-15)


def test_primary_message_parsing_skips_other_sub_packages():
    dh = UR_DH["ur5e"]
    kin = KinematicsInfo((1, 2, 3, 4, 5, 6), dh.theta, dh.a, dh.d, dh.alpha, 2)
    other = struct.pack(">IB", 5 + 7, 0) + b"\x00" * 7  # a robot mode data sub-package, say
    assert kinematics_from_message(robot_state_message(other, kin.pack())) == kin
    assert kinematics_from_message(robot_state_message(other)) is None


def test_primary_message_parsing_refuses_an_overrun():
    dh = UR_DH["ur5e"]
    kin = KinematicsInfo((1, 2, 3, 4, 5, 6), dh.theta, dh.a, dh.d, dh.alpha, 2)
    bad = bytearray(robot_state_message(kin.pack()))
    bad[5:9] = struct.pack(">I", 10_000)  # the sub-package claims more bytes than its message has
    with pytest.raises(DriverError, match="overruns"):
        kinematics_from_message(bytes(bad))


rtde = pytest.importorskip("rtde_control")
from conftest import ROOT
from sim_drivers.ur_emulator.testing import EmulatorProcess  # noqa: E402


def _cfg(tmp_path, calibration=None) -> Path:
    d = yaml.safe_load((ROOT / "config" / "sim_ur.yaml").read_text())
    d["cell"]["data_dir"] = str(tmp_path / "data")
    if calibration is not None:
        d["robot"]["calibration"] = str(calibration)
    path = tmp_path / ("ur_cal.yaml" if calibration else "ur.yaml")
    path.write_text(yaml.safe_dump(d))
    return path


def _cell(*args, timeout=60):
    return subprocess.run(CELL + list(args), capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _controller_fk(q, tool_offset) -> np.ndarray:
    import rtde_control
    ctl = rtde_control.RTDEControlInterface("127.0.0.1", 125.0)
    try:
        return np.asarray(ctl.getForwardKinematics(list(q), list(tool_offset)))
    finally:
        ctl.stopScript()
        ctl.disconnect()


def test_calibration_read_from_the_controller_makes_host_fk_match_its_own(tmp_path):
    factory = tmp_path / "controller_calibration.conf"
    factory.write_text(format_ur_calibration(FACTORY))
    cfg = _cfg(tmp_path)
    out = tmp_path / "robot" / "calibration.conf"
    installation = ["--installation-tcp", "0", "0", "0.15", "0", "0", "0", "--installation-payload", "0.4"]
    with EmulatorProcess(cfg, extra=["--arm-calibration", str(factory), *installation]):
        check = _cell("arm", "check", "--config", str(cfg))  # nominal host model: FK is mm off the controller's
        assert check.returncode == 1 and "run `cell arm calibration`" in check.stderr, check.stderr
        run = _cell("arm", "calibration", "--config", str(cfg), "--out", str(out))
        assert run.returncode == 0, run.stderr
        assert "wrote" in run.stdout and "set robot.calibration" in run.stdout
        again = _cell("arm", "calibration", "--config", str(cfg), "--out", str(out))  # never overwrites unasked
        assert again.returncode == 2 and "--force" in again.stderr
        tool = yaml.safe_load(cfg.read_text())["robot"]["tool_offset"]
        q = np.array([2.5, -1.4, 1.6, -1.8, -1.5, 1.0])
        ctl_pose = _controller_fk(q, tool)
        check = _cell("arm", "check", "--config", str(_cfg(tmp_path, calibration=out)))
        assert check.returncode == 0, check.stderr
        gap = float(check.stdout.split("getForwardKinematics at the current joints: ")[1].split(" mm")[0])
        assert gap < 1e-3, check.stdout
    got = read_ur_calibration(out)
    for k, v in FACTORY.items():
        np.testing.assert_allclose(got[k], v, atol=1e-12)
    nominal = load_robot("ur5e", tool_offset=tool)
    calibrated = load_robot("ur5e", tool_offset=tool, calibration=out)
    before = np.linalg.norm(nominal.fk(q)[:3, 3] - ctl_pose[:3]) * 1000
    after = np.linalg.norm(calibrated.fk(q)[:3, 3] - ctl_pose[:3]) * 1000
    assert before > 0.3, before  # the nominal model is visibly off the controller's own FK (0.44 mm here)
    assert after < 1e-3, after


def test_no_primary_interface_is_one_clear_line(tmp_path):
    cfg = _cfg(tmp_path)
    d = yaml.safe_load(cfg.read_text())
    d["arm"]["host"] = "127.0.0.3"
    cfg.write_text(yaml.safe_dump(d))
    with socket.socket() as s:  # nothing listens on 127.0.0.3
        assert s.connect_ex(("127.0.0.3", 30001)) != 0
    run = _cell("arm", "calibration", "--config", str(cfg), "--out", str(tmp_path / "c.conf"), "--timeout", "2")
    assert run.returncode == 1 and "primary interface" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "c.conf").exists()
