"""Replay drivers on stores written with store.Store: frames and contacts come back in record order,
damage is reported by name, and the whole pick loop re-run on a recording rebuilds the same labels."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from cell.config import ConfigError, parse_config
from cell.hardware import Hardware, build_arm, build_gripper, build_hardware
from cell.loop import PickLoop
from conftest import sim_dict
from drivers.base import EndOfRecording, RecordingError, StopReason
from kinematics import build_robot
from kinematics.camera import Intrinsics
from sim_drivers.build import build_instant_cell
from sim_drivers.replay import ReplayArm, ReplayCamera
from store import Store

W, H = 32, 24
REASONS = ["vacuum_seal", "force", "travel_limit"]


def replay_config(store: Path | None, loop: bool = False, **extra):
    d = sim_dict()
    d["camera"].update(kind="replay", loop=loop, **({"recording": str(store)} if store else {}))
    d["camera"].pop("intrinsics")  # a replay camera's come with each recorded frame
    d["arm"]["kind"] = d["gripper"]["kind"] = "replay"
    for k, v in extra.items():
        d[k].update(v)
    return parse_config(d)


def intr(i: int) -> Intrinsics:
    return Intrinsics(W, H, 30.0 + i, 31.0, 15.5, 11.5, "brown_conrady", (0.01 * i, 0.0, 0.0, 0.0, 0.0))


def images(i: int):
    rng = np.random.default_rng(i)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.9, (H, W)).astype(np.float32)
    depth[i, :] = np.nan
    return rgb, depth


@pytest.fixture
def small_store(tmp_path) -> Path:
    """Three attempts in two episodes; the third has no sim ground truth."""
    robot = build_robot(replay_config(tmp_path).robot)
    root = tmp_path / "store"
    with Store.open(root, cell_id="cell-r") as store:
        for i in range(3):
            rgb, depth = images(i)
            q = np.array([0.1 * i, -1.4, 1.5, -1.6, -1.57, 0.0])
            gt = dict(gt_depth=depth + 0.01, gt_seg=np.full((H, W), i, np.int16)) if i < 2 else {}
            store.append({"episode": i // 2, "bin": "A", "intrinsics": intr(i), "T_base_cam": np.eye(4),
                          "y": int(i == 0), "reason": REASONS[i], "q": q, "force": 5.0 + i, "vacuum": 0.9 - 0.4 * i,
                          "contact": robot.tooltip_position(q), "time": 1000.0 + i}, rgb, depth, **gt)
    return root


# ------------------------------------------------------------------------------------------ camera
def test_camera_plays_frames_in_record_order(small_store):
    cam = ReplayCamera.from_config(replay_config(small_store).camera)
    with cam:
        assert cam.serial == "replay:cell-r" and cam.intrinsics == intr(0)
        frames = [cam.read() for _ in range(3)]
        with pytest.raises(EndOfRecording, match="end of recording after 3 records"):
            cam.read()
    for i, f in enumerate(frames):
        rgb, depth = images(i)
        np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_array_equal(f.depth, depth)  # NaN holes kept
        assert f.depth.dtype == np.float32 and np.isnan(f.depth[i]).all()
        assert f.intrinsics == intr(i) and f.timestamp == 1000.0 + i and f.frame_number == i + 1
        if i < 2:
            np.testing.assert_array_equal(f.ground_truth["segmentation"], np.full((H, W), i))
            assert f.ground_truth["depth"] == pytest.approx(depth + 0.01, nan_ok=True)
        else:
            assert set(f.ground_truth) == {"uid"}


def test_camera_loops(small_store):
    with ReplayCamera(small_store, loop=True) as cam:
        assert [cam.read().frame_number for _ in range(7)] == [1, 2, 3, 1, 2, 3, 1]


@pytest.mark.parametrize("damage", ["no_dir", "not_store", "garbage_db", "empty", "tampered", "missing_frame"])
def test_damaged_stores_fail_clearly(small_store, tmp_path, damage):
    root = small_store
    first = next(iter(sorted((root / "frames").rglob("*.npz"), key=lambda p: p.stat().st_mtime)))
    if damage == "no_dir":
        root = tmp_path / "nowhere"
    elif damage == "not_store":
        root = tmp_path / "plain"
        root.mkdir()
    elif damage == "garbage_db":
        root = tmp_path / "garbage"
        root.mkdir()
        (root / "store.sqlite").write_bytes(np.random.default_rng(0).bytes(8192))
    elif damage == "empty":
        root = tmp_path / "empty"
        Store.open(root, cell_id="e").close()
    elif damage == "tampered":
        data = bytearray(first.read_bytes())
        data[-20] ^= 0xFF
        first.write_bytes(bytes(data))
    elif damage == "missing_frame":
        first.unlink()
    expect = {"no_dir": "no such store directory", "not_store": "not a dataset store",
              "garbage_db": "damaged or not a store database", "empty": "no records to replay",
              "tampered": "record 1 .*does not match its hash", "missing_frame": "record 1 .*is missing"}[damage]
    cam = ReplayCamera(root)
    with pytest.raises(RecordingError, match=expect) as err:
        cam.connect()
        cam.read()
    assert str(root) in str(err.value)
    cam.close()


def test_replay_config_needs_the_store():
    with pytest.raises(ConfigError, match="camera.recording"):
        replay_config(None)


# ------------------------------------------------------------------------------------ arm, gripper
def test_the_replay_drivers_play_the_contacts_back(small_store):
    cfg = replay_config(small_store)
    arm, grip = build_arm(cfg), build_gripper(cfg)
    with arm, grip:
        start = arm.tcp_pose()
        assert np.allclose(start, arm.robot.fk(np.asarray(cfg.arm.home_q)))
        start[2, 3] = 1.2  # well above every recorded contact
        arm.move_to(start, 0.5, 1.0)
        seen = []
        for i in range(3):
            grip.vacuum_on()
            assert not grip.has_seal()
            r = arm.descend_until_contact(0.05, 1.0, 15.0, grip)
            seen.append(r)
            assert r.reason == StopReason(REASONS[i]) and r.force == 5.0 + i
            assert r.vacuum == pytest.approx(0.9 - 0.4 * i)
            assert np.allclose(r.q, [0.1 * i, -1.4, 1.5, -1.6, -1.57, 0.0])
            assert np.allclose(r.tcp_pose, arm.robot.fk(r.q)) and np.allclose(arm.tcp_pose(), r.tcp_pose)
            assert grip.has_seal() == (i == 0) and grip.vacuum_level() == pytest.approx(0.9 - 0.4 * i)
            grip.vacuum_off()
            assert not grip.has_seal() and grip.vacuum_level() == 0.0
            arm.move_to(start, 0.5, 1.0)
        assert seen[0].travel == pytest.approx(start[2, 3] - seen[0].tcp_pose[2, 3])
        with pytest.raises(EndOfRecording):
            arm.descend_until_contact(0.05, 0.5, 15.0, grip)


def test_arm_refuses_a_record_without_joint_angles(tmp_path):
    root = tmp_path / "noq"
    with Store.open(root, cell_id="c") as store:
        store.append({"episode": 0, "bin": "A", "intrinsics": intr(0), "T_base_cam": np.eye(4), "y": 0,
                      "reason": "force"}, *images(0))
    with build_arm(replay_config(root)) as arm:
        with pytest.raises(RecordingError, match="record 1 .*no usable contact"):
            arm.descend_until_contact(0.05, 0.5, 15.0)


# ------------------------------------------------------------------------------------- whole loop
def run_loop(cfg, hw: Hardware, root: Path, attempts: int, robot=None) -> tuple[list, list]:
    store = Store.open(root, cell_id=cfg.cell.id)
    lp = PickLoop(cfg, hw, store, sleep=lambda s: None, robot=robot)
    results = []
    try:
        lp.park()
        for _ in range(attempts):
            results.append(lp.attempt())
    except EndOfRecording:
        pass
    finally:
        lp.close()
    records = list(store.records())
    arrays = [r.arrays() for r in records]
    store.close()
    return records, arrays


def test_the_loop_on_a_recording_rebuilds_its_labels(tmp_path):
    d = copy.deepcopy(sim_dict())
    for section in ("camera", "arm", "gripper"):
        d[section]["kind"] = "instant"
    d["empty_bin"].update(detection="depth")  # a failure streak must not swap bins mid-recording
    cfg = parse_config(d)
    robot = build_robot(cfg.robot)
    cam, arm, grip, reset = build_instant_cell(cfg, robot, seed=3, n_items=12)
    original, orig_arrays = run_loop(cfg, Hardware(cam, arm, grip, reset), tmp_path / "orig", 6, robot)
    assert len(original) == 6 and {r.y for r in original} == {0, 1}  # seals (after the seal wait) and misses

    rcfg = replay_config(tmp_path / "orig", empty_bin={"detection": "depth"})
    hw = build_hardware(rcfg)
    assert isinstance(hw.camera, ReplayCamera) and isinstance(hw.arm, ReplayArm)
    hw.connect()
    try:
        replayed, rep_arrays = run_loop(rcfg, hw, tmp_path / "again", 20)
    finally:
        hw.close()
    assert len(replayed) == 6  # then the recording ended
    for a, b, aa, ba in zip(original, replayed, orig_arrays, rep_arrays):
        for key in ("episode", "bin", "y", "reason", "cmd_u", "cmd_v"):
            assert getattr(a, key) == getattr(b, key), key
        for key in ("g_u", "g_v", "z", "z_cam", "force", "vacuum", "gt_z_cam"):
            assert getattr(b, key) == pytest.approx(getattr(a, key), abs=1e-9), key
        assert np.allclose(a.q, b.q, atol=0) and np.allclose(a.contact, b.contact, atol=1e-12)
        assert a.gt_z_cam is not None and b.extra["camera_serial"] == f"replay:{cfg.cell.id}"
        for k in ("rgb", "depth", "gt_depth"):
            np.testing.assert_array_equal(aa[k], ba[k])


@pytest.mark.slow  # ~15 s; test_the_loop_on_a_recording_rebuilds_its_labels is the default run's replay of the loop
def test_a_sim_recording_replays_with_every_label_it_recorded(tmp_path):
    """Issue 22, item 4: on the MuJoCo cell the probe stops on the floor at its own travel end (the cup
    compressed by gripper.compression), and the recorded joint angles carry encoder noise, a few um below that
    end. The replay took each such contact for one beyond its reach: a travel_limit labelled at the travel
    height (the joint angles of where the descent began), where the recording had a force contact."""
    d = copy.deepcopy(sim_dict())
    d["empty_bin"].update(detection="depth")
    cfg = parse_config(d)
    hw = build_hardware(cfg)
    hw.connect()
    try:
        original, _ = run_loop(cfg, hw, tmp_path / "orig", 40)
    finally:
        hw.close()
    floor = cfg.bins.pick.pose.xyz[2] - cfg.gripper.compression  # where the probe's travel ends
    assert any(r.reason == "force" and r.z < floor for r in original)  # contacts just past the travel end
    rcfg = replay_config(tmp_path / "orig", empty_bin={"detection": "depth"})
    hw = build_hardware(rcfg)
    hw.connect()
    try:
        replayed, _ = run_loop(rcfg, hw, tmp_path / "again", 100)
    finally:
        hw.close()
    for a, b in zip(original, replayed):
        assert (b.reason, b.y) == (a.reason, a.y), \
            f"record {a.id}: recorded {a.reason} at z {a.z:.6f}, replayed {b.reason} at z {b.z:.6f}"
        assert b.z == pytest.approx(a.z, abs=1e-9) and b.z_cam == pytest.approx(a.z_cam, abs=1e-9)
    assert [r.extra.get("replayed_uid") for r in replayed] == [r.uid for r in original]
