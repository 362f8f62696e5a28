"""`cell arm check` and `cell ur-emulator` as a person runs them: state printed and nothing moved, a clean
stop on SIGTERM with the ports free again, and no listening on anything but loopback."""

import signal
import socket
import subprocess
import sys

import pytest
import yaml

pytest.importorskip("rtde_control")

from conftest import ROOT
from sim_drivers.ur_emulator.testing import EmulatorProcess, other_addresses  # noqa: E402

CELL = [sys.executable, "-m", "cell.cli"]


def write_cfg(tmp_path, **arm):
    d = yaml.safe_load((ROOT / "config" / "sim_ur.yaml").read_text())
    d["cell"]["data_dir"] = str(tmp_path / "data")
    d["arm"].update(arm)
    path = tmp_path / "ur.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def test_arm_check_prints_the_state_without_moving(tmp_path):
    cfg = write_cfg(tmp_path)
    # an installation with the config's tool as TCP (check fails otherwise: tests/drivers/test_ur_strict.py) and payload
    # (else the 0.4 kg tool reads as -3.9 N)
    with EmulatorProcess(cfg, extra=["--installation-tcp", "0", "0", "0.15", "0", "0", "0",
                                     "--installation-payload", "0.4"]) as em:
        before = em.admin("status")
        out = subprocess.run(CELL + ["arm", "check", "--config", str(cfg)], capture_output=True, text=True,
                             timeout=60, cwd=ROOT)
        after = em.admin("status")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    for words in ("joint positions (rad): [+2.8409, -1.6955, +1.9129", "TCP pose, controller",
                  "tooltip by FK", "protective stop: no (safety mode NORMAL)", "TCP force", "|F| = ",
                  "vacuum: 0.00 of full, seal no (tool digital input 0); valve closed", "robot mode RUNNING"):
        assert words in text, text
    assert float(text.split("|F| = ")[1].split(" N")[0]) < 3.0  # the F/T reading's noise, nothing touching
    assert after["q"] == before["q"] and after["motion"] is None
    # the installation TCP is read from a freshly started control script, stopped again at once
    assert not after["program"] and "program stopped: received stop script" in " ".join(after["messages"])


def test_emulator_options_set_the_controller_state(tmp_path):
    cfg = write_cfg(tmp_path)
    extra = ["--installation-tcp", "0", "0", "0.1", "0", "0", "0", "--installation-payload", "0.2", "--local-mode",
             "--robot-model", "UR10", "--fieldbus-registers", "--powered-off"]
    with EmulatorProcess(cfg, extra=extra) as em:
        st = em.admin("status")
    assert st["installation_tcp"] == [0, 0, 0.1, 0, 0, 0] and st["tcp_offset"] == [0, 0, 0.1, 0, 0, 0]
    assert st["payload"] == 0.2 and st["tool_mass"] == 0.4  # the config's arm.payload_kg hangs on the flange
    assert st["remote_control"] is False and st["robot_model"] == "UR10" and st["fieldbus_registers"] is True
    assert st["robot_mode"] == 3


def test_arm_check_without_a_controller_names_the_host(tmp_path):
    cfg = write_cfg(tmp_path, host="127.0.0.3", connect_retries=0)
    out = subprocess.run(CELL + ["arm", "check", "--config", str(cfg)], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode == 1 and "UR controller at 127.0.0.3" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("host", ["0.0.0.0", *other_addresses()])
def test_emulator_refuses_a_non_loopback_host(host):
    out = subprocess.run(CELL + ["ur-emulator", "--host", host], capture_output=True, text=True, timeout=60,
                         cwd=ROOT)
    assert out.returncode == 2 and "loopback" in out.stderr and "Traceback" not in out.stderr


def test_the_emulator_listens_on_loopback_only_until_a_clean_sigterm():
    em = EmulatorProcess().start()
    try:
        for port in (29999, 30003, 30004, 30200):
            socket.create_connection(("127.0.0.1", port), timeout=2).close()
            for addr in other_addresses():
                with pytest.raises(OSError):
                    socket.create_connection((addr, port), timeout=2).close()
    finally:
        em.admin.close()
        em.proc.send_signal(signal.SIGTERM)
        rc = em.proc.wait(10)
    assert rc == 0
    for port in (29999, 30003, 30004, 30200):  # free at once for the next emulator (SO_REUSEADDR)
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.close()
