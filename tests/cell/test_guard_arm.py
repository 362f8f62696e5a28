"""A guard that knows the arm: reach, joint limits, tool-down, wrist-3 turns and joint-move limits (issue 25, 5)."""

import subprocess
import sys

import numpy as np
import pytest

from cell.config import load_config
from cell.preflight import check_config
from cell.safety import joint_move_tool_speed, tool_down_angle
from conftest import ROOT, sim_dict, write_config
from drivers.base import SafetyViolation
from kinematics import build_robot

OLD_HOME_Q = [2.8409, -1.6955, 1.9129, -1.7882, -1.5708, 1.2701]  # the templates' home before: tool turned a half turn


def problems_of(tmp_path, mutate):
    d = sim_dict()
    mutate(d)
    cfg = load_config(write_config(tmp_path, d))
    return check_config(cfg, build_robot(cfg.robot))


def check_config_cli(path):
    return subprocess.run([sys.executable, "-m", "cell.cli", "check-config", str(path)], capture_output=True,
                          text=True, cwd=ROOT)


@pytest.mark.parametrize("name", ["sim.yaml", "sim_ur.yaml", "ur5e_realsense.yaml"])
def test_every_shipped_config_passes_the_guard(name):
    cfg = load_config(ROOT / "config" / name)
    robot = build_robot(cfg.robot)
    assert check_config(cfg, robot) == []
    home = robot.fk(np.asarray(cfg.arm.home_q, float))
    assert tool_down_angle(home[:3, :3]) < 1e-3  # the first Cartesian move turns nothing
    assert np.allclose(home[:3, 3], [0.45, 0.0, 0.25], atol=1e-3)  # still above the middle of the bins


def test_an_unreachable_workspace_is_refused_by_check_config(tmp_path):
    d = sim_dict()
    d["safety"]["workspace"]["max"] = [0.75, 0.45, 0.60]  # the templates' box before: its far corners 0.875 m out
    res = check_config_cli(write_config(tmp_path, d))
    assert res.returncode != 0 and "Traceback" not in res.stderr
    lines = [line for line in res.stderr.splitlines() if "safety.workspace" in line]
    assert len(lines) == 1 and "tool down" in lines[0] and "[0.75, 0.45, 0.2]" in lines[0], res.stderr
    d["safety"]["workspace"]["max"] = [1.4, 0.42, 0.60]  # beyond reach in any orientation
    problems = [p for p in problems_of(tmp_path, lambda x: x.update(safety=d["safety"])) if "reach" in p]
    assert any("beyond the ur5e's reach" in p for p in problems), problems


def test_a_home_pose_with_the_tool_up_or_turned_a_half_turn_is_refused(tmp_path):
    robot = build_robot(load_config(ROOT / "config" / "sim.yaml").robot)
    q_up = [2.8409, -1.6955, 1.9129, 1.3534, -1.5708, -1.8715]  # wrist 1 turned: the tool points up
    assert tool_down_angle(robot.fk(q_up)[:3, :3]) > 2.5
    for q, words in ((q_up, "degrees from tool-down"), (OLD_HOME_Q, "180.0 degrees from tool-down")):
        problems = problems_of(tmp_path, lambda d, q=q: d["arm"].__setitem__("home_q", q))
        assert any(p.startswith("arm.home_q: ") and words in p for p in problems), problems


def test_a_home_pose_outside_the_joint_limits_is_refused(tmp_path):
    q = [2.8409, -1.6955, 3.3, -1.7882, -1.5708, -1.8715]  # the elbow beyond +-pi
    problems = problems_of(tmp_path, lambda d: d["arm"].__setitem__("home_q", q))
    assert any(p.startswith("arm.home_q: ") and "joint limits" in p for p in problems), problems


def test_a_wrist_3_turn_beyond_the_limit_is_refused(tmp_path):
    clear = [2.5792, -2.1569, 1.6714, -1.0853, -1.5708, -1.8715 + 3.4]  # home -> clear turns wrist 3 by 3.4 rad
    problems = problems_of(tmp_path, lambda d: d["arm"].__setitem__("camera_clear", {"q": clear}))
    assert any(p.startswith("arm.camera_clear.q: ") and "wrist 3 by 3.400 rad" in p for p in problems), problems


def test_a_held_item_needs_room_under_the_travel_height(tmp_path):
    problems = problems_of(tmp_path, lambda d: d["gripper"].__setitem__("max_item_height", 0.1))  # clearance 0.08
    assert any(p.startswith("safety.clearance: ") and "gripper.max_item_height" in p for p in problems), problems


def test_joint_moves_are_checked_against_each_arm_limit(guarded):
    arm, rec, cfg = guarded
    s = cfg.safety
    home = np.asarray(cfg.arm.home_q, float)
    clear = np.asarray(cfg.arm.camera_clear.q, float)
    turned = home.copy()
    turned[5] += s.max_wrist_turn + 0.1
    beyond = home.copy()
    beyond[2] = 3.3
    for q, speed, acc, match in ((clear, 1.0, s.max_joint_acceleration * 2, "safety.max_joint_acceleration"),
                                 (turned, 1.0, 1.0, "wrist 3 would turn"),
                                 (beyond, 1.0, 1.0, "joint limits")):
        with pytest.raises(SafetyViolation, match=match):
            arm.move_joints(q, speed, acc)
    assert rec.calls == []
    # Tool speed: the move home -> clear at the joint speed limit, with a tool speed limit under its peak.
    peak = joint_move_tool_speed(arm.robot, arm.joint_positions(), clear, s.max_joint_speed)
    assert peak > 0.2
    arm.limits.s = s.model_copy(update={"max_speed": peak / 2})
    with pytest.raises(SafetyViolation, match="over safety.max_speed"):
        arm.move_joints(clear, s.max_joint_speed, 1.0)
    assert rec.calls == []
    slower = arm.joint_move_speed(clear)  # what the loop asks for instead: the move within the tool speed
    assert slower < s.max_joint_speed
    arm.move_joints(clear, slower, 1.0)
    assert len(rec.calls) == 1 and np.allclose(arm.joint_positions(), clear, atol=1e-3)
