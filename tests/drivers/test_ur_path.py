"""A blended path through the real ur_rtde client (moveL(path): the program uploaded again with the path's movels in
exec_move_path) against the emulator (issue 26): the arm ends at the last waypoint with our TCP although the new
program started with the installation's, cuts the blended corner within its radius without stopping there, stops on
a surface met on its guarded last stretch (the controller's watch), and a blend the controller refuses is a one-line
error (the driver's own check, and the emulator's runtime error when one is sent anyway)."""

import threading
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")

from cell.safety import TOOL_DOWN  # noqa: E402
from conftest import emulator_fixtures, sim_ur_cfg_path  # noqa: E402
from drivers.base import SafetyViolation, StopReason  # noqa: E402
from drivers.path import Waypoint  # noqa: E402
from drivers.ur import build_ur  # noqa: E402
from sim_drivers.ur_emulator.controller import FORCE_NOISE_N  # noqa: E402

cfg_path = sim_ur_cfg_path()
cfg, emu = emulator_fixtures(time_scale=2.0)


@pytest.fixture(scope="module")
def arm(emu, cfg):
    arm, _ = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    arm.connect()
    yield arm
    arm.close()


def pose(x, y, z) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = TOOL_DOWN, (x, y, z)
    return T


def spots(cfg):
    a, b = cfg.bins.pick.pose.matrix()[:3, 3], cfg.bins.place.pose.matrix()[:3, 3]
    z = cfg.bins.pick.pose.matrix()[2, 3] + cfg.bins.pick.size[2] + cfg.safety.clearance
    return a, b, z


class Sampler:
    """The TCP positions the receive stream shows while a motion runs (from a thread beside the driver's)."""

    def __init__(self, arm):
        self.r, self.points, self._stop = arm.connection.receive, [], threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.points.append(list(self.r.getActualTCPPose()[:3]))
            time.sleep(0.002)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def test_the_path_cuts_its_blended_corner_and_ends_at_its_last_waypoint_with_our_tcp(emu, cfg, arm):
    a, b, z = spots(cfg)
    assert emu.admin("status")["installation_tcp"] != list(cfg.robot.tool_offset)  # the upload's TCP would be wrong
    arm.move_to(pose(b[0], b[1], z), 0.5, 1.5)
    r = 0.04
    path = [Waypoint(pose(a[0], a[1], z), 0.5, 1.5, r), Waypoint(pose(a[0], a[1], z - 0.1), 0.25, 1.5)]
    with Sampler(arm) as seen:
        assert arm.move_path(path) is None
    pts = np.array(seen.points)
    corner = np.array([a[0], a[1], z])
    gap = float(np.min(np.linalg.norm(pts - corner, axis=1)))
    assert 0.002 < gap < r, gap  # within the radius, not through the corner (no stop there)
    assert np.allclose(arm.tcp_pose()[:3, 3], path[-1].pose[:3, 3], atol=1e-3)
    status = emu.admin("status")
    assert np.allclose(status["tcp_offset"], cfg.robot.tool_offset, atol=1e-6)
    assert status["payload"] == pytest.approx(cfg.arm.payload_kg)
    assert any("program 'rtde_control' started" in m for m in status["messages"])


def test_a_path_ur_rtde_returned_unsent_is_sent_again(emu, cfg, arm, monkeypatch):
    """ur_rtde's moveL(path) uploads the program again and, after a stale look on a loaded host, may return False
    with the path unsent. The new program then runs with the installation's TCP (our set_tcp is in exec_move_path,
    which never ran): the TCP pose jumps 15 cm while the arm stands. The driver tells by the joints, and sends the
    path again (taken for a path run, the jump left the driver waiting out its timeout for a motion never sent)."""
    a, b, z = spots(cfg)
    arm.move_to(pose(b[0], b[1], z), 0.5, 1.5)
    c = arm.connection
    call, unsent = c.call, []

    def stale_look(name, fn, *args, **kw):  # ur_rtde's moveL(path): the program uploaded again, the path not sent
        if name == "moveL" and not unsent and np.ndim(args[0]) == 2:
            unsent.append(call("reuploadScript", c.control.reuploadScript, timeout=6.0))
            return False
        return call(name, fn, *args, **kw)

    monkeypatch.setattr(c, "call", stale_look)
    path = [Waypoint(pose(a[0], a[1], z), 0.5, 1.5, 0.02), Waypoint(pose(a[0], a[1], z - 0.05), 0.25, 1.5)]
    assert arm.move_path(path) is None
    assert unsent and np.allclose(arm.tcp_pose()[:3, 3], path[-1].pose[:3, 3], atol=1e-3)
    assert np.allclose(emu.admin("status")["tcp_offset"], cfg.robot.tool_offset, atol=1e-6)


def test_a_surface_on_the_guarded_last_stretch_stops_the_path_on_the_controller(emu, cfg, arm):
    a, b, z = spots(cfg)
    arm.move_to(pose(b[0], b[1], z), 0.5, 1.5)
    arm.move_to(pose(a[0], a[1], z), 0.5, 1.5)
    floor = emu.admin("status")["surface_z"]
    arm.move_to(pose(b[0], b[1], z), 0.5, 1.5)
    path = [Waypoint(pose(a[0], a[1], z), 0.5, 1.5, 0.03), Waypoint(pose(a[0], a[1], floor - 0.01), 0.05, 1.0)]
    hit = arm.move_path(path, cfg.descent.force_threshold)
    assert hit is not None and hit.reason == StopReason.FORCE and arm.stopped_by == "controller"
    assert hit.tcp_pose[2, 3] > floor - 0.01 and hit.force >= cfg.descent.force_threshold - 3 * FORCE_NOISE_N  # an F/T reading at or after the stop
    arm.move_to(pose(a[0], a[1], z), 0.5, 1.5)


class LateRegisters:
    """The receive interface with packages landing between two reads: each output register is read once 50 ms of
    the controller's time newer than what came before (a loaded host's reader, or the stream catching up)."""

    def __init__(self, r):
        self._r = r

    def __getattr__(self, name):
        return getattr(self._r, name)

    def getOutputIntRegister(self, reg):
        t0, deadline = self._r.getTimestamp(), time.monotonic() + 1.0
        while self._r.getTimestamp() < t0 + 0.05 and time.monotonic() < deadline:
            time.sleep(0.001)
        return self._r.getOutputIntRegister(reg)


def test_the_contact_force_of_a_path_stopped_on_the_controller_is_of_the_stop_not_before_it(emu, cfg, arm, monkeypatch):
    """The watch's verdict is read before the force it returns: the force is of the verdict's package or newer, never
    of a package before the stop (read the other way round, a package landing between the two reads gave a contact
    a force under the threshold the controller stopped at)."""
    a, b, z = spots(cfg)
    arm.move_to(pose(a[0], a[1], z), 0.5, 1.5)
    floor = emu.admin("status")["surface_z"]
    monkeypatch.setattr(arm.connection, "receive", LateRegisters(arm.connection.receive))
    path = [Waypoint(pose(a[0], a[1], z - 0.05), 0.5, 1.5, 0.01), Waypoint(pose(a[0], a[1], floor - 0.01), 0.05, 1.0)]
    hit = arm.move_path(path, cfg.descent.force_threshold)
    assert hit is not None and hit.reason == StopReason.FORCE and arm.stopped_by == "controller"
    assert hit.force >= cfg.descent.force_threshold - 3 * FORCE_NOISE_N  # an F/T reading at or after the stop
    monkeypatch.undo()
    arm.move_to(pose(a[0], a[1], z), 0.5, 1.5)


def test_a_blend_the_controller_refuses_is_refused_by_the_driver_and_by_the_emulator(emu, cfg, arm):
    a, b, z = spots(cfg)
    arm.move_to(pose(b[0], b[1], z), 0.5, 1.5)
    bad = [Waypoint(pose(a[0], a[1], z), 0.5, 1.5, 0.05), Waypoint(pose(a[0], a[1], z - 0.06), 0.25, 1.5)]
    with pytest.raises(SafetyViolation, match="waypoint 0's blend radius 0.05 m is more than half a segment") as e:
        arm.move_path(bad)
    assert "\n" not in str(e.value)
    assert np.allclose(arm.tcp_pose()[:3, 3], [b[0], b[1], z], atol=1e-3)
    # sent anyway, past the driver: the controller's runtime error ends the program, the arm stays where it was
    ctl, r = arm.connection.control, arm.connection.receive
    emu.admin("set", receive_lag_s=0.03)  # this host's receive stream behind the control child's (a loaded host)
    try:
        ctl.moveL([[*bad[0].row()], [*bad[1].row()]], False)
        status = emu.admin("status")
        assert not status["program"] and any("runtime error" in m and "more than half a segment" in m
                                             for m in status["messages"])
        # The receive stream is read from the error on: a package from before shows the new program before its
        # exec_move_path set our TCP (a program starts with the installation's: the flange, 15 cm above the cup)
        deadline = time.monotonic() + 5.0
        while r.getTimestamp() < status["time"] and time.monotonic() < deadline:
            time.sleep(0.002)
        assert np.allclose(arm.tcp_pose()[:3, 3], [b[0], b[1], z], atol=1e-3)
    finally:
        emu.admin("set", receive_lag_s=0.0)
    arm.recover()  # the program again, for whatever runs next
