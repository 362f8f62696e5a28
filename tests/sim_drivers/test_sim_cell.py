"""The simulated cell's drivers: frames, contact labels, suction, picking, faults and safety."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import load_config
from conftest import ROOT
from drivers.base import CameraTimeout, ProtectiveStop, SafetyViolation, StopReason
from sim_drivers import scripted
from sim_drivers.build import build_sim_cell


def config(**over):
    return load_config(ROOT / "config/sim.yaml", over)


@pytest.fixture
def cell():
    return build_sim_cell(config())


def test_frames_carry_sensor_depth_close_to_the_ground_truth(cell):
    f1, f2 = cell.camera.read(), cell.camera.read()
    assert f1.rgb.shape == (128, 128, 3) and f1.depth.dtype == np.float32
    assert f2.frame_number == f1.frame_number + 1 and f2.timestamp > f1.timestamp
    gt = f1.ground_truth
    assert gt["depth"].dtype == np.float32 and gt["segmentation"].dtype == np.int16
    # -1 bins and table, -2 the arm (drawn where it stands: at home_q it hangs over the bins)
    assert set(np.unique(gt["segmentation"])) - {-1, -2} <= {it.index for it in cell.world.items}
    holes = np.isnan(f1.depth).mean()
    assert 0.005 < holes < 0.3
    ok = np.isfinite(f1.depth)
    assert np.median(np.abs(f1.depth[ok] - gt["depth"][ok])) < 0.003
    assert not np.array_equal(f1.depth, f2.depth, equal_nan=True)  # fresh noise every frame
    assert f1.rgb.std() > 10  # an image, not a blank


def test_same_seed_same_frames():
    a, b = build_sim_cell(config()), build_sim_cell(config())
    for _ in range(2):
        fa, fb = a.camera.read(), b.camera.read()
        assert np.array_equal(fa.rgb, fb.rgb) and np.array_equal(fa.depth, fb.depth, equal_nan=True)
        assert fa.timestamp == fb.timestamp
    c = build_sim_cell(config(**{"sim.seed": 1}))
    assert not np.array_equal(c.camera.read().depth, a.camera.read().depth, equal_nan=True)


def test_contact_height_is_the_surface_minus_compression(cell):
    rng = np.random.default_rng(0)
    comp = cell.config.gripper.compression
    robot = cell.arm.robot
    n = 0
    for it in cell.world.items_in_bin("A") + [None]:
        xy, score = (cell.world.bin_box("B")[0][:2], 0.0) if it is None else scripted.best_spot(cell, it.index, rng)
        if not np.isfinite(score):  # no spot where the whole cup lands on this item
            continue
        res = scripted.poke(cell, xy, vacuum=False)
        gt = res.ground_truth
        if gt["early_retract"]:
            continue
        assert res.reason == StopReason.FORCE and res.force >= cell.config.descent.force_threshold
        assert robot.tooltip_z(res.q) == pytest.approx(gt["contact_z"] - comp, abs=2e-4)
        assert np.linalg.norm(robot.tooltip_position(res.q)[:2] - xy) < 2e-4
        assert res.travel > 0 and res.tcp_pose[2, 3] == pytest.approx(robot.tooltip_z(res.q))
        if it is None:  # the empty place bin's floor
            assert gt["item"] is None and gt["surface_z"] == pytest.approx(0.0, abs=1e-9)
        else:
            assert gt["item"] == it.name and gt["optical_class"] == it.optical
        n += 1
    assert n >= 5


def test_the_descent_stops_at_its_travel_limit_or_retracts_early():
    cell = build_sim_cell(config(**{"sim.early_retract_fraction": 1.0}))
    arm, s = cell.arm, cell.config.safety
    xy = cell.world.bin_box("B")[0][:2]
    arm.move_to(scripted.tool_pose([xy[0], xy[1], 0.3]), s.max_speed, s.max_acceleration)
    res = arm.descend_until_contact(0.05, 0.1, 15.0)
    assert res.reason == StopReason.TRAVEL_LIMIT and res.travel == pytest.approx(0.1, abs=1e-6)
    res = scripted.poke(cell, xy, vacuum=False)  # every failed attempt stops early here
    assert res.ground_truth["early_retract"] and res.reason == StopReason.FORCE
    assert cell.arm.robot.tooltip_z(res.q) > res.ground_truth["surface_z"] + 0.002


def test_sealed_items_go_to_the_place_bin(cell):
    rng = np.random.default_rng(1)
    before = len(cell.world.items_in_bin("A"))
    for _ in range(20):
        it = min(cell.world.items_in_bin("A"), key=lambda i: scripted.best_spot(cell, i.index, rng, 8)[1])
        res = scripted.poke(cell, scripted.best_spot(cell, it.index, rng)[0])
        # The vacuum builds for sim.vacuum_rise_s after the touch: the force stops the descent first and the
        # seal shows while the cup waits at the contact pose.
        assert res.reason == StopReason.FORCE and res.vacuum < 0.6
        if cell.gripper.wait_seal(cell.config.gripper.seal_wait_s):
            break
        cell.gripper.vacuum_off()
    assert cell.gripper.has_seal() and cell.gripper.vacuum_level() >= 0.6
    assert cell.world.held is not None and res.ground_truth["seal_prob"] > 0.3
    s = cell.config.safety
    c = cell.world.bin_box("B")[0]
    cell.arm.move_to(scripted.tool_pose([c[0], c[1], 0.35]), s.max_speed, s.max_acceleration)
    assert cell.gripper.has_seal()
    cell.gripper.vacuum_off()
    assert not cell.gripper.has_seal() and cell.gripper.vacuum_level() == 0.0
    assert len(cell.world.items_in_bin("A")) == before - 1 and len(cell.world.items_in_bin("B")) == 1


def test_bins_swap_roles_once_a_scripted_loop_clears_one():
    cell = build_sim_cell(config(**{"sim.n_items": [6, 6], "sim.seed": 2}))
    attempts = scripted.clear_bin(cell, "A", "B", max_attempts=150)
    assert attempts < 150 and not cell.world.items_in_bin("A")
    assert len(cell.world.items_in_bin("B")) + len(cell.escaped) == 6
    scripted.clear_bin(cell, "B", "A", max_attempts=10)  # B is now the pick bin
    assert len(cell.world.items_in_bin("A")) >= 1


def test_items_too_heavy_for_the_cup_drop_off(tmp_path):
    lib = tmp_path / "heavy.yaml"
    lib.write_text("items:\n  - {name: anvil, shape: box, size: [0.12, 0.10, 0.05], mass: 3.0, "
                   "colours: [[0.3, 0.3, 0.3]], suction: {seal_prob: 1.0}}\n")
    cell = build_sim_cell(config(**{"sim.items": [str(lib)], "sim.n_items": [1, 1]}))
    xy = cell.world.item_position(0)[:2]
    scripted.poke(cell, xy)
    assert cell.gripper.wait_seal(cell.config.gripper.seal_wait_s)  # it seals: the label is a success...
    hold = cell.gripper.hold_force()
    assert 3.0 * 9.81 * cell.config.sim.lift_safety_factor > hold > 3.0 * 9.81
    s = cell.config.safety
    cell.arm.move_to(scripted.tool_pose([xy[0], xy[1], 0.3]), s.max_speed, s.max_acceleration)
    assert not cell.gripper.has_seal() and cell.gripper.dropped == ["anvil_0"]  # ...but it falls off
    assert cell.world.held is None and cell.world.bin_of(0) == "A"


def test_porous_items_seal_less_often():
    from sim_drivers.sim_robot import Touch

    cell = build_sim_cell(config())
    g = cell.gripper
    rates = {}
    for leak in (0.0, 0.3):
        ok = 0
        for _ in range(200):
            g.on, g.sealed_on, g.touch = True, None, Touch(-1, 0.95, leak, np.eye(4))
            ok += g.try_seal()
            g.sealed_on = None
        rates[leak] = ok / 200
    assert rates[0.0] > 0.9 and rates[0.3] < rates[0.0] - 0.1


def test_fault_injection(cell):
    s = cell.config.safety
    arm = cell.arm
    pose = scripted.tool_pose([0.45, -0.2, 0.3])
    arm.inject_protective_stop()
    assert not arm.is_protective_stopped()
    with pytest.raises(ProtectiveStop):
        arm.move_to(pose, s.max_speed, s.max_acceleration)
    assert arm.is_protective_stopped()
    with pytest.raises(ProtectiveStop):
        arm.descend_until_contact(0.05, 0.1, 15.0)
    arm.recover()
    arm.move_to(pose, s.max_speed, s.max_acceleration)
    np.testing.assert_allclose(arm.tcp_pose(), pose, atol=1e-6)
    cell.camera.inject_timeouts(2)
    for _ in range(2):
        with pytest.raises(CameraTimeout):
            cell.camera.read(timeout=0.5)
    assert cell.camera.read().frame_number == 1


def test_safety_limits(cell):
    s = cell.config.safety
    arm = cell.arm
    with pytest.raises(SafetyViolation, match="speed"):
        arm.move_to(scripted.tool_pose([0.45, -0.2, 0.3]), s.max_speed * 2, s.max_acceleration)
    with pytest.raises(SafetyViolation, match="workspace"):
        arm.move_to(scripted.tool_pose([0.45, -0.2, -0.1]), s.max_speed, s.max_acceleration)
    with pytest.raises(SafetyViolation, match="joint limits"):
        arm.move_joints(np.array([0, 0, 4.0, 0, 0, 0]), 1.0, 1.0)
    arm.move_to(scripted.tool_pose([0.45, -0.2, 0.3]), s.max_speed, s.max_acceleration)
    tilted = scripted.tool_pose([0.45, -0.2, 0.3])
    tilted[:3, :3] = np.eye(3)  # tool pointing up
    arm.move_to(tilted, s.max_speed, s.max_acceleration)
    with pytest.raises(SafetyViolation, match="pointing down"):
        arm.descend_until_contact(0.05, 0.1, 15.0)
    t0 = cell.world.time
    arm.move_to(scripted.tool_pose([0.45, 0.2, 0.3]), 0.5, s.max_acceleration)
    assert cell.world.time - t0 == pytest.approx(0.4 / 0.5 + 0.5 / s.max_acceleration)
