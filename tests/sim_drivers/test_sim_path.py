"""The blended path (issue 26): drivers.path's geometry and timing, and the sim's arm running it in simulated time as
a controller would: it ends at the last waypoint, passes each blended waypoint within its radius, never stops there
(less time than a stop at each), and refuses a blend the controller refuses before anything moves."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import load_config
from cell.safety import TOOL_DOWN
from conftest import sim_dict, write_config
from drivers.base import Arm, SafetyViolation
from drivers.path import BlendedPath, PathError, Waypoint, check_blends
from kinematics import build_robot
from sim_drivers.build import build_sim_cell


def pose(x, y, z) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = TOOL_DOWN, (x, y, z)
    return T


def corner_path(cfg, blend: float = 0.04):
    """Over bin B at travel height -> over bin A at travel height (blended) -> 10 cm down into A."""
    a, b = cfg.bins.pick.pose.matrix()[:3, 3], cfg.bins.place.pose.matrix()[:3, 3]
    z = cfg.bins.pick.pose.matrix()[2, 3] + cfg.bins.pick.size[2] + cfg.safety.clearance
    start = pose(b[0], b[1], z)
    return start, [Waypoint(pose(a[0], a[1], z), 0.5, 2.0, blend), Waypoint(pose(a[0], a[1], z - 0.1), 0.25, 2.0, 0.0)]


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("simpath")
    cfg = load_config(write_config(tmp, sim_dict()))
    robot = build_robot(cfg.robot)
    return cfg, build_sim_cell(cfg, robot=robot)


def test_the_blend_passes_within_its_radius_of_the_corner_and_reaches_the_end(sim):
    cfg, _ = sim
    start, path = corner_path(cfg, blend=0.04)
    bp = BlendedPath(start, path)
    corner = path[0].pose[:3, 3]
    gap = float(np.min(np.linalg.norm(bp.points - corner, axis=1)))
    assert 0.0 < gap < 0.04  # cut the corner, within the radius
    far = np.linalg.norm(bp.points - corner, axis=1) > 0.04 + 1e-9  # outside the blend sphere: on the segments
    on_lines = np.minimum(np.abs(bp.points[far, 2] - corner[2]), np.linalg.norm(bp.points[far, :2] - corner[:2], axis=1))
    assert np.max(on_lines) < 1e-9
    assert np.allclose(bp.pose_at(bp.duration), path[-1].pose)
    s = [bp.s_at(t) for t in np.linspace(0.0, bp.duration, 400)]
    assert np.all(np.diff(s) >= -1e-12) and s[-1] == pytest.approx(bp.length)


@pytest.mark.parametrize("blends, says", [((0.07, 0.0), "more than half a segment"),
                                          ((0.04, 0.01), "the last waypoint"),
                                          ((-0.01, 0.0), "must be >= 0")])
def test_a_blend_the_controller_refuses_is_a_one_line_error_naming_the_waypoint(sim, blends, says):
    cfg, _ = sim
    start, path = corner_path(cfg)
    bad = [Waypoint(w.pose, w.speed, w.acceleration, r) for w, r in zip(path, blends)]
    with pytest.raises(PathError, match=says) as e:
        check_blends(start, bad)
    assert "waypoint" in str(e.value) and "\n" not in str(e.value)


def test_overlapping_blends_are_refused():
    T0, T1, T2, T3 = pose(0.3, 0.0, 0.3), pose(0.3, 0.2, 0.3), pose(0.3, 0.3, 0.3), pose(0.3, 0.3, 0.1)
    path = [Waypoint(T1, 0.5, 1.0, 0.06), Waypoint(T2, 0.5, 1.0, 0.05), Waypoint(T3, 0.5, 1.0, 0.0)]
    with pytest.raises(PathError, match="overlap"):
        check_blends(T0, path)


def test_the_sim_arm_runs_the_path_in_less_simulated_time_than_stops_at_each_waypoint(sim):
    cfg, cell = sim
    arm, world = cell.arm, cell.world
    start, path = corner_path(cfg)
    times = {}
    # the contract's default (Arm.move_path) on the same arm: a stop at every waypoint, as a driver that cannot blend
    for name, run in (("blended", arm.move_path), ("stops", lambda p: Arm.move_path(arm, p))):
        arm.move_to(start, 0.5, 2.0)
        t0 = world.time
        assert run(path) is None
        times[name] = world.time - t0
        assert np.allclose(arm.tcp_pose()[:3, 3], path[-1].pose[:3, 3], atol=1e-4)
    assert times["blended"] < times["stops"] - 0.05, times
    assert times["blended"] == pytest.approx(BlendedPath(start, path).duration)


def test_the_sim_arm_refuses_a_bad_blend_and_a_fast_waypoint_before_it_moves(sim):
    cfg, cell = sim
    arm = cell.arm
    start, path = corner_path(cfg)
    arm.move_to(start, 0.5, 2.0)
    q0 = arm.q.copy()
    with pytest.raises(SafetyViolation, match="waypoint 0's blend radius"):
        arm.move_path([Waypoint(path[0].pose, 0.5, 2.0, 0.3), path[1]])
    with pytest.raises(SafetyViolation, match="waypoint 1"):
        arm.move_path([path[0], Waypoint(path[1].pose, 5.0, 2.0, 0.0)])
    assert np.array_equal(arm.q, q0)
