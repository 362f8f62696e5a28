"""The one safety guard: nothing unsafe reaches the driver, and an unsafe config refuses to start."""

import numpy as np
import pytest

from cell.config import load_config
from cell.loop import TOOL_DOWN
from cell.preflight import check_config
from conftest import sim_dict, write_config
from drivers.base import SafetyViolation
from kinematics import build_robot


def pose(x, y, z):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = TOOL_DOWN, (x, y, z)
    return T


def test_safe_moves_pass(guarded):
    arm, rec, cfg = guarded
    arm.move_to(pose(0.45, -0.2, 0.25), 0.5, 1.0)
    arm.move_to(pose(0.45, -0.2, 0.05), 0.5, 1.0)  # inside the pick bin, below its rim
    arm.descend_until_contact(0.05, 0.05, 15.0)
    assert rec.calls == ["move_to", "move_to", "descend_until_contact"]


@pytest.mark.parametrize("target, speed, acc, match", [
    ((0.45, 0.0, 0.9), 0.5, 1.0, "outside the workspace"),  # up to the camera
    ((0.9, 0.0, 0.3), 0.5, 1.0, "outside the workspace"),
    ((0.45, 0.0, 0.05), 0.5, 1.0, "below the bins' rim"),  # between the bins, into the walls
    ((0.45, -0.2, 0.25), 5.0, 1.0, "speed 5.0"),
    ((0.45, -0.2, 0.25), 0.5, 50.0, "acceleration 50.0"),
    ((float("nan"), 0.0, 0.3), 0.5, 1.0, "finite"),
])
def test_unsafe_moves_never_reach_the_driver(guarded, target, speed, acc, match):
    arm, rec, cfg = guarded
    with pytest.raises(SafetyViolation, match=match):
        arm.move_to(pose(*target), speed, acc)
    assert rec.calls == []


def test_path_through_a_wall_is_refused(guarded):
    arm, rec, cfg = guarded
    arm.move_to(pose(0.45, -0.2, 0.05), 0.5, 1.0)
    with pytest.raises(SafetyViolation, match="below the bins' rim"):
        arm.move_to(pose(0.45, 0.2, 0.05), 0.5, 1.0)  # straight across to the other bin, low
    assert rec.calls == ["move_to"]


def test_descent_limits(guarded):
    arm, rec, cfg = guarded
    arm.move_to(pose(0.45, -0.2, 0.2), 0.5, 1.0)
    with pytest.raises(SafetyViolation, match="speed 0.5"):
        arm.descend_until_contact(0.5, 0.1, 15.0)
    with pytest.raises(SafetyViolation, match="force threshold 500"):
        arm.descend_until_contact(0.05, 0.1, 500.0)
    with pytest.raises(SafetyViolation, match="outside the workspace"):
        arm.descend_until_contact(0.05, 0.5, 15.0)  # through the floor
    with pytest.raises(SafetyViolation, match="joint speed"):
        arm.move_joints(np.asarray(cfg.arm.home_q), 9.0, 1.0)
    assert rec.calls == ["move_to"]


def test_unsafe_configs_are_refused(tmp_path):
    cfg = load_config(write_config(tmp_path, sim_dict()))
    assert check_config(cfg, build_robot(cfg.robot)) == []
    cases = [
        (lambda d: d["bins"]["place"]["pose"].__setitem__("xyz", [0.45, -0.1, 0.0]), "overlap"),
        (lambda d: d["bins"]["pick"]["pose"].__setitem__("xyz", [0.7, -0.2, 0.0]), "leaves the workspace"),
        (lambda d: d["descent"].__setitem__("speed", 0.5), "descent.speed"),
        (lambda d: d["descent"].__setitem__("force_threshold", 100.0), "descent.force_threshold"),
        (lambda d: d["camera"]["T_base_cam"].__setitem__("xyz", [0.45, 0.0, 0.4]), "camera"),
        (lambda d: d["safety"].__setitem__("clearance", 0.6), "travel height"),
        (lambda d: d["arm"].__setitem__("home_q", [0, -1.57, 1.57, -1.57, -1.57, 0]), "arm.home_q"),
    ]
    for mutate, expected in cases:
        d = sim_dict()
        mutate(d)
        cfg = load_config(write_config(tmp_path, d))
        problems = check_config(cfg, build_robot(cfg.robot))
        assert any(expected in p for p in problems), (expected, problems)


def test_rising_out_of_a_small_overshoot_below_the_floor_is_allowed(guarded):
    arm, rec, cfg = guarded
    rec.arm.pose = pose(0.45, -0.2, -0.012)  # braked 12 mm past the workspace floor in the pick bin
    arm.move_to(pose(0.45, -0.2, 0.25), 0.5, 1.0)
    assert rec.calls == ["move_to"]
    rec.arm.pose = pose(0.45, -0.2, -0.012)
    with pytest.raises(SafetyViolation):
        arm.move_to(pose(0.45, 0.0, 0.25), 0.5, 1.0)  # but not sideways out of it
    rec.arm.pose = pose(0.45, -0.2, -0.2)
    with pytest.raises(SafetyViolation):
        arm.move_to(pose(0.45, -0.2, 0.25), 0.5, 1.0)  # nor from far outside


def test_preflight_builds_the_robot_model_once(tmp_path, monkeypatch):
    """`cell check-config` builds the robot model for check_config and hands that one to the drivers."""
    import cell.hardware
    import kinematics
    from cell.preflight import preflight
    from conftest import instant_dict

    built = []

    def counted(section):
        built.append(section)
        return build_robot(section)

    monkeypatch.setattr(kinematics, "build_robot", counted)  # preflight's own import
    monkeypatch.setattr(cell.hardware, "build_robot", counted)  # the drivers' Parts
    problems, _ = preflight(load_config(write_config(tmp_path, instant_dict(tmp_path / "data"))))
    assert problems == []
    assert len(built) == 1
