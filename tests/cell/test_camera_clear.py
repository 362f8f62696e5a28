"""Issue 12, item 1: the camera must see the pick bin without the arm in it, and a run starts with a joint
move home.

The simulated camera draws the arm (capsule proxies from FK of its joint angles) into depth, colour and
the ground-truth segmentation (id -2), so a stored frame shows the arm wherever it was at the capture.
The pick loop captures at the camera-clear pose after the motion ended (or at the place bin after a carry,
where the view test says the arm is out of the pick bin's picture), and takes only a frame stamped after
the arm came to rest."""

from __future__ import annotations

import copy

import cv2
import numpy as np
import pytest

from cell.config import load_config
from cell.frame_capture import CameraFault
from cell.hardware import Hardware
from cell.loop import TOOL_DOWN, PickLoop
from cell.preflight import check_config
from cell.safety import SafetyLimits
from conftest import sim_dict, write_config
from drivers.base import Camera, ProtectiveStop
from kinematics import build_robot
from kinematics.arm_view import ARM_SEGMENTATION_ID, arm_hides_bin, bin_corners
from kinematics.camera import Intrinsics
from sim_drivers.build import build_instant_cell, build_sim_cell
from store import Store


def sim_config(tmp_path, **arm):
    d = copy.deepcopy(sim_dict())
    d["cell"]["data_dir"] = str(tmp_path / "data")
    d["retrain"]["enabled"] = False
    d["arm"].update(arm)
    return load_config(write_config(tmp_path, d))


def bin_mask(frame, cfg, bin_name: str) -> np.ndarray:
    """Pixels of a bin's image region: its inner volume's corners projected, filled (pixel geometry,
    independent of the loop's own view test)."""
    b = cfg.bins.pick if bin_name == "A" else cfg.bins.place
    T_cam_base = np.linalg.inv(cfg.camera.T_base_cam.matrix())
    pc = bin_corners(b.pose.matrix(), b.size) @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    uv = frame.intrinsics.project(pc)
    mask = np.zeros(frame.depth.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(cv2.convexHull(uv.astype(np.float32))[:, 0]).astype(np.int32), 1)
    return mask.astype(bool)


def arm_in_bin(seg: np.ndarray, mask: np.ndarray) -> int:
    return int(((seg == ARM_SEGMENTATION_ID) & mask).sum())


def travel(x, y, z):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = TOOL_DOWN, (x, y, z)
    return T


# ------------------------------------------------------------------------------- the sim draws the arm
def test_a_frame_taken_above_the_pick_point_shows_the_arm_in_every_channel(tmp_path):
    cfg = sim_config(tmp_path)
    cell = build_sim_cell(cfg)
    c = np.asarray(cfg.bins.pick.pose.xyz)
    limits = SafetyLimits(cfg)
    cell.arm.move_to(travel(c[0], c[1], limits.travel_z), cfg.safety.max_speed, cfg.safety.max_acceleration)
    f = cell.camera.read()
    seg, mask = f.ground_truth["segmentation"], bin_mask(f, cfg, "A")
    arm = (seg == ARM_SEGMENTATION_ID) & mask
    assert arm.sum() > 50  # the tool and the wrist above it hide a good part of the bin
    # Depth: over the bin the arm is nearer the camera than the bin's rim; colour: the arm's grey.
    cam_z = cfg.camera.T_base_cam.xyz[2]
    gt = f.ground_truth["depth"][arm]
    assert np.all(gt < cam_z - cfg.bins.pick.size[2])
    assert np.nanmedian(f.depth[arm]) < cam_z - cfg.bins.pick.size[2]
    assert abs(float(np.median(f.rgb[arm].astype(float))) - 0.8 * 255) < 40
    # ...and at the camera-clear pose none of it is in either bin's picture.
    cell.arm.move_joints(np.asarray(cfg.arm.camera_clear.q), cfg.safety.max_joint_speed, cfg.safety.max_acceleration)
    g = cell.camera.read()
    for name in ("A", "B"):
        assert arm_in_bin(g.ground_truth["segmentation"], bin_mask(g, cfg, name)) == 0
    assert g.timestamp > f.timestamp and g.timestamp == cell.camera.clock()


def test_the_view_test_agrees_with_the_drawn_arm(tmp_path):
    """kinematics.arm_view (what the loop and check-config trust) against what the sim camera draws."""
    cfg = sim_config(tmp_path)
    cell = build_sim_cell(cfg)
    robot, T = cell.camera.robot, cfg.camera.T_base_cam.matrix()
    b = cfg.bins.pick
    rng = np.random.default_rng(0)
    limits = SafetyLimits(cfg)
    for _ in range(8):
        x, y = rng.uniform(0.3, 0.6), rng.uniform(-0.37, 0.37)
        cell.arm.move_to(travel(x, y, limits.travel_z), cfg.safety.max_speed, cfg.safety.max_acceleration)
        f = cell.camera.read()
        drawn = arm_in_bin(f.ground_truth["segmentation"], bin_mask(f, cfg, "A"))
        if drawn:  # the test may be cautious (a margin), never blind
            assert arm_hides_bin(robot, cell.arm.q, T, b.pose.matrix(), b.size)


# ------------------------------------------------------------------------------- the loop's captures
def run_loop(cfg, tmp_path, attempts: int):
    robot = build_robot(cfg.robot)
    cell = build_sim_cell(cfg, robot=robot)
    store = Store.open(tmp_path / f"store-{id(cfg)}", cell_id="t")
    events = []
    hw = Hardware(cell.camera, cell.arm, cell.gripper, cell.reset_bins, cell)
    lp = PickLoop(cfg, hw, store, log=lambda e, **k: events.append((e, k)), sleep=lambda s: None, robot=robot)
    lp.park()
    for _ in range(attempts):
        lp.attempt()
    lp.close()
    recs = [r.poke() for r in store.records()]
    store.close()
    return recs, events


def frames_with_arm_in_pick_bin(recs, cfg) -> int:
    bad = 0
    for r in recs:
        assert r.gt_seg is not None
        frame = type("F", (), {"intrinsics": Intrinsics.from_dict(r.intrinsics), "depth": r.gt_seg})()
        bad += arm_in_bin(r.gt_seg, bin_mask(frame, cfg, r.bin)) > 0
    return bad


@pytest.mark.parametrize("place_y", [0.2, 0.25])
def test_no_stored_frame_shows_the_arm_in_the_pick_bin(tmp_path, place_y):
    """With the shipped bins the forearm over the place bin's centre comes within the view margin of the
    pick bin's picture, so every frame is taken at the camera-clear pose; with the place bin 5 cm further
    out the view test allows the overlap, and the frames taken at the place bin are clean too."""
    d = copy.deepcopy(sim_dict())
    d["cell"]["data_dir"], d["retrain"]["enabled"] = str(tmp_path / "data"), False
    d["bins"]["place"]["pose"]["xyz"][1] = place_y
    cfg = load_config(write_config(tmp_path, d))
    recs, events = run_loop(cfg, tmp_path, 14)
    assert len(recs) >= 10
    assert frames_with_arm_in_pick_bin(recs, cfg) == 0
    assert sum(r.extra["carried"] for r in recs) > 0
    assert events[0][0] == "home"
    ahead = {k["frame_number"] for e, k in events if e == "capture_ahead"}
    if place_y == 0.2:
        assert not ahead
    else:  # the next poke's frame taken on the way to the place bin, once the arm was out of view, and stored
        assert ahead & {r.extra["frame_number"] for r in recs}
        assert all(k["during_carry"] for e, k in events if e == "capture_ahead")
        for i, (e, _) in enumerate(events):  # taken during the carry: before its poke was done and logged
            if e == "capture_ahead":
                assert events[i + 1][0] == "pick" and events[i + 1][1]["carried"]


def test_without_the_clear_pose_stored_frames_show_the_arm(tmp_path):
    """The same loop with camera_clear: null captures wherever the arm waits (above the last pick point
    after a miss): the check above would fail, so the drawing and the check both work."""
    cfg = sim_config(tmp_path, camera_clear=None)
    recs, _ = run_loop(cfg, tmp_path, 10)
    assert frames_with_arm_in_pick_bin(recs, cfg) > 0


# ----------------------------------------------------------------------------------- stale frames
class Buffered(Camera):
    """A camera whose driver hands out the frame queued at its previous read (a frame queue one deep), as
    a streaming camera delivers the frame exposed before the request: the first read after a motion is
    exposed before the arm stopped."""

    def __init__(self, cam):
        self.cam, self.queued, self.reads = cam, None, []

    def connect(self): ...

    def close(self): ...

    @property
    def intrinsics(self):
        return self.cam.intrinsics

    def clock(self):
        return self.cam.clock()

    def read(self, timeout=None):
        read_at = self.cam.clock()
        frame, self.queued = self.queued, self.cam.read(timeout)
        frame = frame or self.cam.read(timeout)
        self.reads.append((frame, read_at))
        return frame


class Recorder:
    """Wraps an arm: records each motion call, with the camera's clock once it returned."""

    def __init__(self, arm, camera=None):
        self.arm, self.camera, self.calls = arm, camera, []

    def __getattr__(self, name):
        attr = getattr(self.arm, name)
        if name in ("move_to", "move_joints", "descend_until_contact", "recover"):
            def record(*a, **k):
                out = attr(*a, **k)
                self.calls.append((name, a, None if self.camera is None else self.camera.clock()))
                return out
            return record
        return attr


def instant_loop(instant_config, tmp_path, camera=None):
    robot = build_robot(instant_config.robot)
    cam, arm, grip, reset = build_instant_cell(instant_config, robot, seed=3, n_items=6)
    cam = camera(cam) if camera else cam
    rec = Recorder(arm, cam)
    store = Store.open(tmp_path / "store", cell_id="t")
    events = []
    lp = PickLoop(instant_config, Hardware(cam, rec, grip, reset), store, log=lambda e, **k: events.append((e, k)),
                  sleep=lambda s: None, robot=robot)
    return lp, rec, cam, store, events


def test_only_frames_exposed_after_the_arm_stopped_are_used(instant_config, tmp_path):
    lp, rec, cam, store, events = instant_loop(instant_config, tmp_path, Buffered)
    lp.park()
    for _ in range(6):
        lp.attempt()
    lp.close()
    stored = [r.extra["frame_number"] for r in store.records()]
    store.close()
    assert len(stored) >= 4 and any(e == "stale_frames" for e, _ in events)
    served = {f.frame_number: (f, read_at) for f, read_at in cam.reads}
    stops = [t for name, _, t in rec.calls if name != "recover"]
    for n in stored:
        f, read_at = served[n]
        last_stop = max(t for t in stops if t <= read_at)
        assert f.timestamp > last_stop  # exposed after the arm came to rest, never the frame queued before


def test_a_camera_whose_stamps_never_pass_its_clock_is_a_camera_fault(instant_config, tmp_path):
    class Behind(Buffered):
        def read(self, timeout=None):
            f = self.cam.read(timeout)
            f.timestamp -= 3600.0  # stamped on another clock
            return f

    lp, _, _, store, _ = instant_loop(instant_config, tmp_path, Behind)
    with pytest.raises(CameraFault, match="stamped before the arm stopped"):
        lp.attempt()
    lp.close()
    store.close()


# ---------------------------------------------------------------------------------- start of a run
def test_a_run_moves_home_by_joints_at_its_start_with_each_recover(instant_config, tmp_path):
    lp, rec, cam, store, _ = instant_loop(instant_config, tmp_path)
    lp.park()  # what the daemon does first, after connecting
    first = rec.calls[0]
    assert first[0] == "move_joints" and np.allclose(first[1][0], instant_config.arm.home_q)
    lp.attempt()
    rec.arm.inject_protective_stop()  # the next motion ends in a protective stop
    with pytest.raises(ProtectiveStop):
        lp.attempt()
    n = len(rec.calls)
    lp.recover()
    lp.attempt()
    after = [c for c in rec.calls[n:] if c[0] != "recover"]
    assert after[0][0] == "move_joints" and np.allclose(after[0][1][0], instant_config.arm.home_q)
    lp.close()
    store.close()


def test_every_move_to_the_clear_pose_passes_the_safety_guard(instant_config, tmp_path):
    """The joint move to the clear pose is checked from the arm's joint angles: from any place the loop
    leaves the arm (above a missed poke, over the place bin, after a swap) its path stays clear of the walls.
    (The instant arm's joints once stayed at the last contact while its tool moved: the guard then saw a
    path from inside the bin and refused it, pausing the cell at its first swap.)"""
    lp, rec, cam, store, events = instant_loop(instant_config, tmp_path)
    lp.park()
    for _ in range(80):
        lp.attempt()
        np.testing.assert_allclose(lp.robot.fk(rec.arm.joint_positions()), rec.arm.tcp_pose(), atol=1e-6)
    assert lp.state.swaps >= 1
    lp.close()
    store.close()


def test_a_cartesian_clear_pose_is_reached_by_a_linear_move(tmp_path):
    d = copy.deepcopy(sim_dict())
    for section in ("camera", "arm", "gripper"):
        d[section]["kind"] = "instant"
    d["cell"]["data_dir"], d["retrain"]["enabled"] = str(tmp_path / "data"), False
    d["arm"]["camera_clear"] = {"pose": {"xyz": [0.25, 0.0, 0.45], "rpy": [3.141592653589793, 0.0, 0.0]}}
    cfg = load_config(write_config(tmp_path, d))
    lp, rec, cam, store, _ = instant_loop(cfg, tmp_path)
    lp.attempt()
    lp.park()
    assert rec.calls[0][0] == "move_joints" and rec.calls[-1][0] == "move_to"
    np.testing.assert_allclose(rec.arm.tcp_pose(), cfg.arm.camera_clear.pose.matrix(), atol=1e-9)
    lp.close()
    store.close()


# ----------------------------------------------------------------------------------- check-config
def test_check_config_refuses_a_clear_pose_in_the_cameras_view(tmp_path):
    robot = build_robot(sim_config(tmp_path).robot)
    assert not [p for p in check_config(sim_config(tmp_path), robot) if "camera_clear" in p]
    home = list(sim_dict()["arm"]["home_q"])  # the home pose hangs the wrist over the bins
    problems = check_config(sim_config(tmp_path, camera_clear={"q": home}), robot)
    assert any(p.startswith("arm.camera_clear.q:") and "bins.pick" in p for p in problems), problems
    over_pick = {"pose": {"xyz": [0.45, -0.2, 0.3], "rpy": [3.141592653589793, 0.0, 0.0]}}
    problems = check_config(sim_config(tmp_path, camera_clear=over_pick), robot)
    assert any(p.startswith("arm.camera_clear.pose:") and "bins.pick" in p for p in problems), problems
    outside = {"pose": {"xyz": [0.25, 0.0, 0.65], "rpy": [3.141592653589793, 0.0, 0.0]}}
    problems = check_config(sim_config(tmp_path, camera_clear=outside), robot)
    assert any(p.startswith("arm.camera_clear.pose:") and "workspace" in p for p in problems), problems


# ------------------------------------------------------------------------------ through the UR emulator
@pytest.mark.slow  # ~15 s; the sim's test_no_stored_frame_shows_the_arm_in_the_pick_bin is in the default run
def test_through_ur_rtde_no_stored_frame_shows_the_arm(tmp_path):
    """The real driver against the emulator's bin world: its camera draws the emulated arm where ur_rtde
    moved it (a frame at home_q shows it over the pick bin), and the loop's stored frames do not."""
    pytest.importorskip("rtde_control")
    import yaml

    from cell.hardware import build_hardware
    from conftest import ROOT
    from sim_drivers.ur_emulator.testing import EmulatorProcess

    d = yaml.safe_load((ROOT / "config" / "sim_ur.yaml").read_text())
    d["cell"]["data_dir"], d["retrain"]["enabled"] = str(tmp_path / "data"), False
    d["arm"].update(frequency_hz=250.0, protective_stop_holdoff_s=1.0)
    d["bins"]["place"]["pose"]["xyz"][1] = 0.25  # out of the pick bin's view at the place bin: captures ahead
    cfg = load_config(write_config(tmp_path, d))
    events = []
    with EmulatorProcess(write_config(tmp_path, d, "emu.yaml"), world="bins", time_scale=3.0,
                         log=tmp_path / "emulator.log"):
        hw = build_hardware(cfg)
        hw.connect()
        store = Store.open(tmp_path / "store", cell_id="t")
        try:
            lp = PickLoop(cfg, hw, store, log=lambda e, **k: events.append((e, k)))
            lp.park()
            lp.arm.move_joints(np.asarray(cfg.arm.home_q), cfg.safety.max_joint_speed, cfg.safety.max_acceleration)
            t = hw.camera.clock()
            f = hw.camera.read()
            assert f.timestamp > t  # stamped on the host's wall clock at the render, after the move
            assert arm_in_bin(f.ground_truth["segmentation"], bin_mask(f, cfg, "A")) > 50
            lp.park()
            for _ in range(6):
                lp.attempt()
            lp.close()
            recs = [r.poke() for r in store.records()]
        finally:
            store.close()
            hw.close()
    assert len(recs) >= 4
    assert frames_with_arm_in_pick_bin(recs, cfg) == 0
    assert events[0][0] == "home"
    carried = sum(r.extra["carried"] for r in recs)
    during = [k for e, k in events if e == "capture_ahead" and k["during_carry"]]
    assert carried and len(during) == carried  # through ur_rtde too, every carry took the next frame on the way


@pytest.mark.parametrize("reports_speeds", [True, False])
def test_a_capture_waits_until_the_arm_stands_still(instant_config, tmp_path, reports_speeds):
    """After a move returns, a tracking arm may still be settling: the capture waits until the joint speeds
    the driver reports fall under STILL_RAD_S (or, from a driver that reports none, until two readings
    STILL_DT apart agree), and no longer once it is still."""
    from cell.frame_capture import STILL_RAD_S

    lp, rec, cam, store, events = instant_loop(instant_config, tmp_path)
    lp.park()
    slept = []
    lp.frames.sleep = slept.append
    arm = lp.arm.arm
    settling = iter([0.2, 0.05, 0.5 * STILL_RAD_S] if reports_speeds else [])
    creep = iter([1e-2, 3e-3, 0.0, 0.0])  # joint offsets of successive readings: creeping, then at rest
    base = arm.joint_positions()
    arm.joint_speeds = (lambda: np.full(6, next(settling, 0.0))) if reports_speeds else (lambda: None)
    arm.joint_positions = lambda: base + next(creep, 0.0)
    lp.frames.settled()
    if reports_speeds:
        assert len(slept) == 2  # two looks at a moving arm, the third finds it still
    else:
        assert len(slept) == 3 and not any(e == "arm_not_still" for e, _ in events)
    slept.clear()
    lp.frames.settled()  # standing still already: no wait with speeds to look at
    assert len(slept) == (0 if reports_speeds else 1)
    lp.close()
    store.close()
