"""The guard checks a blended path whole before the driver sees it (issue 26): the blends, every waypoint's limits,
and the tool's actual path, blends included, each refusal one line naming the waypoint."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import load_config
from cell.safety import TOOL_DOWN, SafeArm, SafetyLimits
from conftest import sim_dict, write_config
from drivers.base import SafetyViolation
from drivers.path import Waypoint
from kinematics import build_robot
from sim_drivers.build import build_sim_cell


def pose(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = TOOL_DOWN, p
    return T


class Counting:
    """The sim's arm, counting the paths that reach it."""

    def __init__(self, arm):
        self.arm, self.paths = arm, 0

    def __getattr__(self, name):
        return getattr(self.arm, name)

    def move_path(self, path, force_threshold=None, during=None):
        self.paths += 1
        return self.arm.move_path(path, force_threshold, during)


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    cfg = load_config(write_config(tmp_path_factory.mktemp("guardpath"), sim_dict()))
    robot = build_robot(cfg.robot)
    cell = build_sim_cell(cfg, robot=robot)
    limits = SafetyLimits(cfg)
    arm = Counting(cell.arm)
    return cfg, limits, SafeArm(arm, limits, robot), arm


def spots(limits):
    a, b = limits.bins["A"], limits.bins["B"]
    ca, cb = (a.lo + a.hi) / 2, (b.lo + b.hi) / 2
    return ca, cb, limits.travel_z


def refused(safe, inner, path, force=None) -> str:
    before = inner.paths
    with pytest.raises(SafetyViolation) as e:
        safe.move_path(path, force)
    assert inner.paths == before, "a refused path reached the driver"
    assert "\n" not in str(e.value)
    return str(e.value)


def test_a_guarded_path_into_the_pick_bin_passes_and_reaches_its_end(guarded):
    cfg, limits, safe, inner = guarded
    ca, cb, z = spots(limits)
    safe.move_to(pose([cb[0], cb[1], z]), 0.5, 2.0)
    path = [Waypoint(pose([ca[0], ca[1], z]), 0.5, 2.0, 0.04), Waypoint(pose([ca[0], ca[1], limits.rim_z - 0.02]), 0.25, 2.0)]
    hit = safe.move_path(path, cfg.descent.force_threshold)
    at, end = safe.tcp_pose()[:3, 3], path[-1].pose[:3, 3]
    assert inner.paths == 1 and np.allclose(at[:2], end[:2], atol=1e-4)
    # at its end, or stopped on an item of the (random) pile on its guarded last stretch
    assert (hit is None and abs(at[2] - end[2]) < 1e-4) or (hit.reason.value == "force" and at[2] > end[2])


def test_a_path_whose_segment_leaves_the_workspace_or_crosses_a_wall_is_refused(guarded):
    cfg, limits, safe, inner = guarded
    ca, cb, z = spots(limits)
    safe.move_to(pose([cb[0], cb[1], z]), 0.5, 2.0)
    out = limits.workspace.hi + [0.0, 0.0, 0.05]
    msg = refused(safe, inner, [Waypoint(pose([ca[0], ca[1], z]), 0.5, 2.0, 0.02), Waypoint(pose(out), 0.5, 2.0)])
    assert "waypoint 1" in msg and "outside the workspace" in msg
    # From down in bin B straight across to over bin A: both ends are allowed, the line between them cuts the wall.
    safe.move_to(pose([cb[0], cb[1], limits.bins["B"].lo[2] + 0.01]), 0.5, 2.0)
    msg = refused(safe, inner, [Waypoint(pose([ca[0], ca[1], z]), 0.5, 2.0)])
    assert "on the way to waypoint 0" in msg and "not inside a bin" in msg


def test_a_path_the_controller_would_refuse_or_an_unguarded_dive_is_refused(guarded):
    cfg, limits, safe, inner = guarded
    ca, cb, z = spots(limits)
    safe.move_to(pose([cb[0], cb[1], z]), 0.5, 2.0)
    over, down = pose([ca[0], ca[1], z]), pose([ca[0], ca[1], limits.rim_z - 0.02])
    assert "more than half a segment" in refused(safe, inner, [Waypoint(over, 0.5, 2.0, 0.06), Waypoint(down, 0.25, 2.0)], 10.0)
    msg = refused(safe, inner, [Waypoint(over, 0.5, 2.0, 0.04), Waypoint(down, 0.25, 2.0)])
    assert "waypoint 1" in msg and "guarded descent" in msg
    msg = refused(safe, inner, [Waypoint(over, 0.5, 2.0, 0.04), Waypoint(down, 0.5, 2.0)], 10.0)
    assert "waypoint 1" in msg and f"(0, {cfg.safety.max_approach_speed}]" in msg
    msg = refused(safe, inner, [Waypoint(over, cfg.safety.max_speed * 2, 2.0, 0.04), Waypoint(down, 0.25, 2.0)], 10.0)
    assert "waypoint 0" in msg and "speed" in msg
    msg = refused(safe, inner, [Waypoint(over, 0.5, 2.0, 0.04), Waypoint(down, 0.25, 2.0)], cfg.safety.max_force * 2)
    assert "max_force" in msg
