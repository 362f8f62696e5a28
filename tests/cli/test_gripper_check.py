"""`cell gripper check`: the vacuum's rise, release and contact-to-seal times measured through the Arm and
Gripper contracts (every motion through SafeArm), checked against the simulated cell's vacuum (simulated
time, exact) and the UR emulator's through the real ur_rtde client (on the controller's own timestamps,
within tens of ms), and the seal_wait_s / seal_latency_s it writes into the config. The emulator tests use its fixed ports:
not to be run in parallel with another emulator test."""

from __future__ import annotations

from statistics import median

import numpy as np
import pytest
import yaml

from cell.cli.commands import gripper_cmds
from cell.cli.commands.gripper_cmds import Measurement, suggest
from cell.cli.main import main
from cell.config import load_config
from conftest import ROOT, write_config
from sim_drivers.sim_robot import pressed

SLAB = "items:\n  - {name: plate, shape: box, size: [0.12, 0.10, 0.02], mass: 0.2, colours: [[0.3, 0.3, 0.3]], " \
       "suction: {seal_prob: 1.0}}\n"


def sim_cfg(tmp_path, rise):
    """The sim cell with one flat plate that always seals (leak-free) in the pick bin and no faulty force
    readings: every trial counts, and the truth is the sim gripper's own trip delay."""
    (tmp_path / "plate.yaml").write_text(SLAB)
    text = (ROOT / "config" / "sim.yaml").read_text()  # as shipped, comments and all: the command keeps them
    for old, new in (("data_dir: data/sim", f"data_dir: {tmp_path / 'data'}"), ("n_items: [10, 16]", "n_items: [1, 1]"),
                     ("items: [config/items/consumer.yaml]", f"items: [{tmp_path / 'plate.yaml'}]"),
                     ("early_retract_fraction: 0.05", "early_retract_fraction: 0.0"),
                     ("vacuum_rise_s: 0.15", f"vacuum_rise_s: {rise}")):
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    return path


def spy_measure(monkeypatch, on_gripper=None):
    """Keep what `measure` returns (the CLI prints it); `on_gripper(gripper)` sees the gripper it builds."""
    seen = {}
    real_measure, real_build = gripper_cmds.measure, gripper_cmds._build

    def build(cfg):
        arm, gripper = real_build(cfg)
        if on_gripper is not None:
            on_gripper(gripper)
        seen["gripper"] = gripper
        return arm, gripper

    def measure(*a, **k):
        seen["m"] = real_measure(*a, **k)
        return seen["m"]
    monkeypatch.setattr(gripper_cmds, "_build", build)
    monkeypatch.setattr(gripper_cmds, "measure", measure)
    return seen


def plate_xy(path):
    from sim_drivers.build import build_sim_cell
    cell = build_sim_cell(load_config(path))  # the same seed drops the plate where the command's cell will
    return [f"{v:.4f}" for v in cell.world.item_position(0)[:2]]


def test_on_the_sim_cell_the_times_are_the_simulated_vacuums(tmp_path, monkeypatch, capsys):
    path = sim_cfg(tmp_path, rise=0.25)
    before = path.read_text()
    truth = []  # the sim gripper's trip delay (seal to switch) at each seal the command waited for

    def watch(g):
        # The plate is not nudged by the presses (the sim steps physics for that, simulated time that is no
        # part of the vacuum's): it stays put, and contact to seal input is exactly the vacuum's.
        g.world.press = lambda *a, **k: 0.0
        real = g.wait_seal

        def wait_seal(timeout, sealed=True):
            ok = real(timeout, sealed)
            if ok and sealed:
                truth.append(g.trip_delay())
            return ok
        g.wait_seal = wait_seal
    seen = spy_measure(monkeypatch, watch)
    speed, comp = 0.05, load_config(path).gripper.compression
    args = ["gripper", "check", "--config", str(path), "--trials", "3", "--speed", str(speed), "--at", *plate_xy(path)]
    assert main([*args, "--yes"]) == 0
    m = seen["m"]
    assert len(m.rise) == len(m.latency) == 3 and not m.failed and len(truth) == 6
    # Valve opened on the pressed cup: the seal input trips the trip delay later (0.25 s on a plateau of 0.9).
    assert m.rise == pytest.approx(truth[0::2], abs=1e-5)
    assert all(0.2 < r < 0.3 for r in m.rise)
    # At 50 mm/s the simulated cup bottoms out (its force stop) 80 ms after it touched and sealed, before the
    # switch trips; its bellows pass the 5 N contact force (the default, above the F/T's precision) as it bottoms
    # out, and the sim reports no force ramp on the way up, so the contact is not back-dated: contact (the
    # force) to the seal input is the trip delay less those 80 ms.
    assert m.latency == pytest.approx([t - pressed(5.0, comp) / speed for t in truth[1::2]], abs=1e-5)
    assert pressed(5.0, comp) == pytest.approx(comp) and m.backdated == [0.0] * 3
    assert all(0 <= r < 0.2 for r in m.release)  # the cup lets go as the valve closes; the plate settles meanwhile
    cfg = load_config(path)
    assert cfg.gripper.seal_wait_s == suggest(m, 0.05)["gripper.seal_wait_s"]
    assert max(m.rise) < cfg.gripper.seal_wait_s <= 0.5  # covers the slowest seal, by 1.5 x + 50 ms, rounded up
    assert cfg.gripper.seal_latency_s == pytest.approx(round(median(m.latency), 2))
    # The loop's stops at descent.speed (50 mm/s): the cup bottoms out before every seal input, so a seal stop
    # never happens and gripper.stop_compression moves no label; pressed no further than at the 5 N contact force,
    # where the simulated cup has bottomed out already.
    sc = cfg.gripper.stop_compression
    assert m.seal_forced == 3 and not m.seal_press and sc.seal == sc.force == pytest.approx(0.0, abs=1e-4)
    text = path.read_text()
    assert "# the loop waits this long at contact" in text and text != before  # comments kept
    assert (tmp_path / "cfg.yaml.bak").read_text() == before
    out = capsys.readouterr().out
    assert "vacuum rise" in out and "suggested: gripper.seal_wait_s" in out


def test_without_yes_or_a_terminal_nothing_is_written(tmp_path, monkeypatch, capsys):
    path = sim_cfg(tmp_path, rise=0.15)
    before = path.read_text()
    seen = spy_measure(monkeypatch)
    assert main(["gripper", "check", "--config", str(path), "--trials", "1", "--at", *plate_xy(path)]) == 0
    assert path.read_text() == before and "not written" in capsys.readouterr().out
    assert 0.1 < seen["m"].rise[0] < 0.2
    assert not seen["gripper"].on  # the valve is closed again


def test_bad_arguments_or_kinds_are_refused_in_one_line(tmp_path, capsys):
    path = sim_cfg(tmp_path, rise=0.15)
    assert main(["gripper", "check", "--config", str(path), "--contact-force", "20"]) == 2
    assert "--contact-force 20: must be above the F/T sensor's precision (3.5 N, which its error alone reaches) and below " \
           "descent.force_threshold (15 N)" in capsys.readouterr().err
    assert main(["gripper", "check", "--config", str(path), "--contact-force", "2.5"]) == 2  # the default before issue 25
    err = capsys.readouterr().err
    assert "--contact-force 2.5: must be above the F/T sensor's precision (3.5 N" in err and len(err.strip().splitlines()) == 1
    assert main(["gripper", "check", "--config", str(path), "--lip-force", "6"]) == 2
    assert "--lip-force 6: must be at least 0 and below --contact-force" in capsys.readouterr().err
    assert main(["gripper", "check", "--config", str(path), "--at", "0.9", "0.0"]) == 2
    assert "not inside a bin" in capsys.readouterr().err
    d = yaml.safe_load(path.read_text())
    for section in ("camera", "arm", "gripper"):
        d[section]["kind"] = "instant"  # the test doubles: no valve, no clock to time one on
    assert main(["gripper", "check", "--config", str(write_config(tmp_path, d, "i.yaml"))]) == 2
    err = capsys.readouterr().err
    assert "arm.kind is 'instant'" in err and len(err.strip().splitlines()) == 1


def test_the_ramp_fit_finds_the_foot_and_the_stiffness_under_noise():
    rng = np.random.default_rng(3)
    z = np.linspace(0.046, 0.055, 120)  # the rise: from the pressed cup (4 mm in) to 5 mm clear of the surface
    f = 1250.0 * np.maximum(0.0, 0.05 - z) + rng.normal(0.0, 0.5, z.size)
    f[z < 0.0462] += 2000.0 * (0.0462 - z[z < 0.0462]) / 0.0002  # bottomed out: left out (over the threshold)
    foot, k = gripper_cmds.ramp_fit(z, f, below=5.0)
    assert foot == pytest.approx(0.05, abs=3e-4) and k == pytest.approx(1250.0, rel=0.15)
    assert gripper_cmds.ramp_fit(z[z > 0.0502], f[z > 0.0502], below=5.0) is None  # noise alone: no ramp
    step = np.where(z < 0.0462, 30.0, 0.0) + rng.normal(0.0, 0.5, z.size)  # a cup that bottoms out at once
    assert gripper_cmds.ramp_fit(z, step, below=5.0) is None


def test_the_suggestion_covers_the_slowest_seal_rounded_up():
    m = Measurement(rise=[0.15, 0.16], latency=[0.17, 0.20, 0.18])
    assert suggest(m, 0.05) == {"gripper.seal_wait_s": 0.35, "gripper.seal_latency_s": 0.18}  # 0.2 x 1.5 + 0.05
    m = Measurement(rise=[0.151], latency=[-0.02])  # a seal input before the force threshold: no back-dating
    assert suggest(m, 0.05) == {"gripper.seal_wait_s": 0.3, "gripper.seal_latency_s": 0.0}  # 0.2765 up to 0.3


# ------------------------------------------------------------------------------------ the UR emulator
@pytest.fixture(scope="module")
def ur_cfg(tmp_path_factory):
    pytest.importorskip("rtde_control")
    d = yaml.safe_load((ROOT / "config" / "sim_ur.yaml").read_text())
    d["cell"]["data_dir"] = str(tmp_path_factory.mktemp("data"))
    d["arm"].update(frequency_hz=250.0, protective_stop_holdoff_s=0.5, connect_retries=3)
    d["retrain"]["enabled"] = False
    return d


@pytest.fixture(scope="module")
def emu(ur_cfg, tmp_path_factory):
    from sim_drivers.ur_emulator.testing import EmulatorProcess
    path = write_config(tmp_path_factory.mktemp("cfg"), ur_cfg)
    # Half real time: the command times the vacuum on the controller's own clock (its RTDE timestamps), so the
    # figures are the emulated vacuum's however late either process is scheduled; on the host's clock they would
    # read twice as long. A host late to read the seal is late by half as much of the controller's time.
    em = EmulatorProcess(path, time_scale=0.5, log=tmp_path_factory.mktemp("log") / "emulator.log").start()
    yield em
    em.stop()


PLATE = {"name": "plate", "center": [0.45, -0.2], "size": [0.12, 0.12, 0.05]}  # a block on the pick bin's floor


# ~8 s a trial at half real time (three slow descents, the vacuum's own times); the shorter rise only in the slow run.
@pytest.mark.slow  # ~35 s of real-time emulator; the sim twin (test_on_the_sim_cell_the_times_are_the_simulated_vacuums) is default
@pytest.mark.parametrize("rise, trials", [(0.25, 2), (0.15, 3)])
def test_the_emulators_vacuum_is_timed_on_the_controllers_clock(emu, ur_cfg, tmp_path, monkeypatch, rise, trials):
    from sim_drivers.ur_emulator.arm import K_SOFT

    emu.admin("set", vacuum_rise_s=rise)
    emu.admin("reset", world={"floor_z": 0.0, "boxes": [PLATE]})
    path = write_config(tmp_path, ur_cfg)
    seen = spy_measure(monkeypatch)
    speed, lip = 0.02, 2.5
    assert main(["gripper", "check", "--config", str(path), "--trials", str(trials), "--yes"]) == 0
    m, cfg = seen["m"], load_config(path)
    assert len(m.rise) == trials and m.surface_z == pytest.approx(0.05, abs=0.002)
    # The emulator's vacuum reaches the switch's threshold vacuum_rise_s after the valve opens on a pressed cup.
    assert abs(median(m.rise) - rise) < 0.03 and max(m.rise) < rise + 0.05, m.rise
    # Its cup seals once pressed half its compression, K_SOFT * compression / 2 = 2.5 N: the lip force, to which the
    # contact stop at the default 5 N (above the F/T's 3.5 N precision) is back-dated along the cup's ramp.
    seal_after_contact = (0.5 * cfg.gripper.compression - lip / K_SOFT) / speed
    assert abs(median(m.latency) - (rise + seal_after_contact)) < 0.04, m.latency
    assert all(r < 0.05 for r in m.release) and len(m.release_blown) == trials  # sim_ur.yaml has a blow-off
    assert cfg.gripper.seal_wait_s >= max(m.rise + m.latency) * 1.5 and cfg.gripper.seal_wait_s > rise + 0.05
    assert cfg.gripper.seal_latency_s == pytest.approx(rise, abs=0.04)
    # The back-dating: the 2.5 N from lip to threshold at K_SOFT, 2 mm at 20 mm/s; the ramp's foot is the plate's top.
    assert median(m.backdated) == pytest.approx((5.0 - lip) / K_SOFT / speed, abs=0.03), m.backdated  # seen: 0.11
    assert all(abs(z - 0.05) < 0.001 for z in m.contact_z), m.contact_z  # seen: 0.03, 0.37 mm; the stop: 4 mm under
    # Without it (the estimate before issue 25, at the threshold now needed) the latency reads 0.1 s short.
    assert abs(median([t - b for t, b in zip(m.latency, m.backdated, strict=True)]) - rise) > 0.06
    assert not emu.admin("status")["valve"]
