"""`cell teach bins` end to end: freedrive against the UR emulator (ur_rtde unmodified: its teachMode /
endTeachMode, the emulator's admin port moving the slack arm to known corners), and touches against the
simulated cell whose bins stand elsewhere than the config says. Both must write the true bins within a mm.
The emulator as strict as a controller about teach mode: no trajectory while in it, no push outside it."""

from pathlib import Path

import numpy as np
import pytest

from cell.cli.main import main
from cell.config import load_config
from conftest import ROOT
from kinematics import build_robot, pose_from_xyz_rpy
from settings.yaml_edit import edited_text
from sim_drivers.ur_emulator.admin import AdminError

R_CUP = 0.017  # the configs' cup_diameter / 2


def derived(tmp_path: Path, base: str, updates: dict) -> Path:
    """A shipped config with `updates` (dotted paths), comments and style kept, data under tmp_path."""
    text = edited_text((ROOT / "config" / base).read_text(), {"cell.data_dir": str(tmp_path / "data"), **updates})
    path = tmp_path / base
    path.write_text(text)
    return path


def corners(centre, yaw, size, inset):
    """The inner floor's corners inset by `inset` from both walls, in Box.corners_xy's order."""
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = size[0] / 2 - inset, size[1] / 2 - inset
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return np.asarray(centre[:2]) + local @ np.array([[c, s], [-s, c]])


def assert_bin(b, centre, yaw, size):
    assert np.asarray(b.pose.xyz) == pytest.approx(centre, abs=1e-3)
    assert b.pose.rpy[2] == pytest.approx(yaw, abs=np.radians(0.2))  # 0.2 deg: 0.5 mm over the bin's length
    assert np.asarray(b.size) == pytest.approx(size, abs=1e-3)


# ----------------------------------------------------------------------------- the simulated cell
TRUE_SIM = {"pick": ([0.453, -0.196, 0.002], np.radians(1.5), (0.30, 0.34, 0.12)),
            "place": ([0.447, 0.203, 0.002], np.radians(-1.0), (0.30, 0.34, 0.12))}


def test_poke_teach_finds_bins_that_stand_elsewhere_than_configured(tmp_path, monkeypatch, capsys):
    """The simulated world's bins are shifted, turned and raised 2 mm; the config has them a few cm larger
    where the drawing says (as the poke method asks). The effective tool is the configured one (true length
    = tool_offset z + the cup's compression), so touches see true heights."""
    import sim_drivers.build
    from sim_drivers.scene import Bin

    def true_bins(cfg):
        return {k: Bin(k, pose_from_xyz_rpy(xyz, [0, 0, yaw]), size)
                for k, (xyz, yaw, size) in zip("AB", TRUE_SIM.values())}

    monkeypatch.setattr(sim_drivers.build, "sim_bins", true_bins)
    path = derived(tmp_path, "sim.yaml", {"sim.n_items": [0, 0], "sim.tool_length": 0.154,
                                          "bins.pick.size": [0.33, 0.37, 0.12], "bins.place.size": [0.33, 0.37, 0.12]})
    before = path.read_text()
    assert main(["teach", "bins", "--config", str(path), "--yes"]) == 0
    out = capsys.readouterr().out
    assert "bins.pick: 80 touches" in out and "written" in out
    cfg = load_config(path)
    for name, (xyz, yaw, size) in TRUE_SIM.items():
        assert_bin(getattr(cfg.bins, name), xyz, yaw, size)
    text = path.read_text()
    assert text.count("#") == before.count("#")  # the comments stay
    assert (tmp_path / "sim.yaml.bak").read_text() == before


def test_poke_teach_refuses_a_config_smaller_than_the_bin(tmp_path, capsys):
    """Below the rims the cup may only go inside a configured bin: a config no larger than the bin leaves the
    poke no room to find the wall, and the command says so instead of writing a wrong bin."""
    path = derived(tmp_path, "sim.yaml", {"sim.n_items": [0, 0]})
    before = path.read_text()
    assert main(["teach", "bins", "--config", str(path), "--bins", "place", "--yes"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "make bins.place.size a few cm larger" in err[0], err
    assert path.read_text() == before


def test_the_simulated_arm_refuses_freedrive(tmp_path, capsys):
    path = derived(tmp_path, "sim.yaml", {})
    assert main(["teach", "bins", "--config", str(path), "--method", "freedrive", "--yes"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no freedrive" in err[0] and "--method poke" in err[0], err


# -------------------------------------------------------------------------------- the UR emulator
TRUE_UR = {"pick": ([0.452, -0.197, 0.0], np.radians(1.2), (0.30, 0.34, 0.12)),
           "place": ([0.448, 0.204, 0.003], np.radians(-0.8), (0.29, 0.33, 0.11))}


@pytest.fixture(scope="module")
def ur_cfg(tmp_path_factory):
    return derived(tmp_path_factory.mktemp("ur"), "sim_ur.yaml", {})


@pytest.fixture(scope="module")
def emu(ur_cfg, tmp_path_factory):
    pytest.importorskip("rtde_control")
    from sim_drivers.ur_emulator.testing import EmulatorProcess

    em = EmulatorProcess(ur_cfg, log=tmp_path_factory.mktemp("log") / "emulator.log").start()
    yield em
    em.stop()


def test_freedrive_teach_writes_the_corners_the_arm_was_pushed_to(emu, ur_cfg, monkeypatch, capsys):
    cfg = load_config(ur_cfg)
    robot = build_robot(cfg.robot)
    q, stops = np.asarray(cfg.arm.home_q, float), []
    for xyz, yaw, size in TRUE_UR.values():
        floor = xyz[2]
        tips = [(*c, floor) for c in corners(xyz, yaw, size, R_CUP)]
        tips.append((xyz[0] + 0.1, xyz[1] + size[1] / 2 + 0.007, floor + size[2]))  # on the rim, mid-wall
        for tip in tips:
            q = robot.ik(pose_from_xyz_rpy(tip, [np.pi, 0, 0]), q)
            stops.append(q.copy())
    pushes = iter(stops)

    def person_at_the_arm(prompt):  # Enter, once the arm has been pushed where the prompt asks
        emu.admin("freedrive", q=next(pushes).tolist())
        return ""

    monkeypatch.setattr("builtins.input", person_at_the_arm)
    assert main(["teach", "bins", "--config", str(ur_cfg), "--yes"]) == 0
    assert next(pushes, None) is None  # every corner and rim was asked for
    out = capsys.readouterr().out
    assert "freedrive ended" in out
    taught = load_config(ur_cfg)
    for name, (xyz, yaw, size) in TRUE_UR.items():
        assert_bin(getattr(taught.bins, name), xyz, yaw, size)
    st = emu.admin("status")
    assert st["teach_mode"] is False
    assert any("teach mode (freedrive) on" in m for m in st["messages"])
    assert any("teach mode (freedrive) off: end_teach_mode() called" in m for m in st["messages"])


def test_teach_mode_alone_lets_a_push_move_the_arm(emu, ur_cfg):
    from drivers.base import DriverError, StoppedOnController
    from drivers.ur import URArm

    cfg = load_config(ur_cfg)
    emu.admin("reset")
    with pytest.raises(AdminError, match="not in teach mode"):
        emu.admin("freedrive", q=list(cfg.arm.home_q))
    arm = URArm.from_config(cfg.arm, cfg.robot.tool_offset)
    arm.connect()
    try:
        arm.teach_mode()
        assert emu.admin("status")["teach_mode"] is True
        T = arm.tcp_pose()
        up = T.copy()
        up[2, 3] += 0.02
        q0 = emu.admin("status")["q"]
        with pytest.raises(DriverError):
            arm.move_to(up, 0.1, 0.5)
        st = emu.admin("status")
        assert st["q"] == pytest.approx(q0, abs=1e-9)  # nothing moved
        assert any("cannot follow a trajectory in teach mode" in m for m in st["messages"])
        assert st["teach_mode"] is False  # the runtime error ended the program, and teach mode with it
        arm.end_teach_mode()  # nothing to end: no program
        with pytest.raises(StoppedOnController):  # a program the host's watchdog did not stop is a person's to restart
            arm.move_to(up, 0.1, 0.5)
        arm.recover()  # `cell resume`: the program starts again, and the next motion moves
        arm.move_to(up, 0.1, 0.5)
        assert arm.tcp_pose()[2, 3] == pytest.approx(up[2, 3], abs=1e-3)
    finally:
        arm.close()
