"""The replay camera and arm stay in step (issue 10, item 13): each replayed record pairs the frame and the
contact of one source record, also after a frame goes missing and the loop goes on (what `cell resume` does).

Before the fix the camera and the arm each walked the store on their own: a frame that failed to load moved
the camera on and not the arm, and every later record paired frame N+1 with the contact of record N."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from cell.config import parse_config
from cell.hardware import Hardware, build_arm, build_camera, build_hardware
from cell.loop import PickLoop
from drivers.base import CameraTimeout, DriverError, EndOfRecording, RecordingError
from kinematics import build_robot
from sim_drivers.build import build_instant_cell
from sim_drivers.replay import ReplayCamera
from store import Store
from test_replay import replay_config, run_loop, sim_dict, small_store  # noqa: F401  (a fixture)

N_SOURCE = 8
SKIP = 3  # the source record (1-based id) whose frame goes missing


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A store written by the loop on the instant cell: the recording to replay."""
    d = copy.deepcopy(sim_dict())
    for section in ("camera", "arm", "gripper"):
        d[section]["kind"] = "instant"
    d["empty_bin"].update(detection="depth")  # a failure streak must not swap bins mid-recording
    cfg = parse_config(d)
    robot = build_robot(cfg.robot)
    cam, arm, grip, reset = build_instant_cell(cfg, robot, seed=5, n_items=12)
    root = tmp_path_factory.mktemp("sync") / "orig"
    records, _ = run_loop(cfg, Hardware(cam, arm, grip, reset), root, N_SOURCE, robot)
    assert len(records) == N_SOURCE
    return root


class DroppingCamera:
    """Wraps the replay camera: the frame of read number `drop` is read off the tape and lost in transit
    (the loop sees a timeout and retries), like a frame the sensor never delivered."""

    def __init__(self, inner: ReplayCamera, drop: int):
        self.inner, self.drop, self.reads = inner, drop, 0

    def read(self, timeout=None):
        frame = self.inner.read(timeout)
        self.reads += 1
        if self.reads == self.drop:
            raise CameraTimeout("replay: frame lost in transit")
        return frame

    def __getattr__(self, name):
        return getattr(self.inner, name)


def replay_with_resume(source_root: Path, out: Path, how: str):
    """Replays `source_root` through the pick loop; a driver error pauses the attempt and the loop goes on
    after parking, as the daemon does on `cell resume`."""
    rcfg = replay_config(source_root, empty_bin={"detection": "depth"})
    hw = build_hardware(rcfg)
    if how == "missing_file":
        with Store.open(source_root, readonly=True) as s:  # the frame file of record SKIP is gone
            rec = [r for r in s.records() if r.id == SKIP][0]
        missing = source_root / rec.frame_file
        saved = missing.read_bytes()
        missing.unlink()
    else:
        hw.camera = DroppingCamera(hw.camera, SKIP)
    faults = []
    hw.connect()
    store = Store.open(out, cell_id=rcfg.cell.id)
    lp = PickLoop(rcfg, hw, store, sleep=lambda s: None)
    try:
        lp.park()
        for _ in range(3 * N_SOURCE):
            try:
                lp.attempt()
            except EndOfRecording:
                break
            except DriverError as exc:
                faults.append(str(exc))
                lp.park()  # `cell resume`
    finally:
        lp.close()
        hw.close()
        if how == "missing_file":
            missing.write_bytes(saved)
    records = list(store.records())
    arrays = [r.arrays() for r in records]
    store.close()
    return records, arrays, faults


@pytest.mark.parametrize("how", ["missing_file", "dropped_frame"])
def test_every_replayed_record_pairs_with_its_own_frame_at_its_contact(source, tmp_path, how):
    with Store.open(source, readonly=True) as s:
        src = list(s.records())
        src_arrays = {r.uid: r.arrays() for r in src}
    by_uid = {r.uid: r for r in src}
    replayed, arrays, faults = replay_with_resume(source, tmp_path / "again", how)
    if how == "missing_file":
        assert len(faults) == 1 and f"record {SKIP} " in faults[0] and "is missing" in faults[0]
    else:
        assert faults == []
    # Every source record but the lost one, once each, in order.
    assert [r.extra["replayed_uid"] for r in replayed] == [r.uid for r in src if r.id != SKIP]
    for b, ba in zip(replayed, arrays):
        a = by_uid[b.extra["replayed_uid"]]
        aa = src_arrays[a.uid]
        where = f"replayed record {b.id} (contact of source record {a.id})"
        for k in ("rgb", "depth"):
            np.testing.assert_array_equal(ba[k], aa[k], err_msg=f"{where}: {k} is another record's frame")
        assert b.extra["frame_number"] == a.id, where  # the replay camera's frame number is the record id
        for key in ("y", "reason"):
            assert getattr(b, key) == getattr(a, key), (where, key)
        for key in ("z", "g_u", "g_v", "z_cam", "force", "vacuum"):
            assert getattr(b, key) == pytest.approx(getattr(a, key), abs=1e-9), (where, key)
        assert np.array_equal(a.q, b.q), where


# ------------------------------------------------------------------------------- the shared tape
def test_the_drivers_of_one_config_share_one_tape(small_store):  # noqa: F811
    cfg = replay_config(small_store)
    cam, arm = build_camera(cfg), build_arm(cfg)
    with cam, arm:
        for i in range(1, 4):
            frame = cam.read()
            r = arm.descend_until_contact(0.05, 0.5, 15.0)
            assert frame.ground_truth["uid"] == r.ground_truth["replayed_uid"] and frame.frame_number == i
        with pytest.raises(EndOfRecording):
            cam.read()


def test_arm_refuses_a_second_contact_for_one_frame(small_store):  # noqa: F811
    cfg = replay_config(small_store)
    cam, arm = build_camera(cfg), build_arm(cfg)
    with cam, arm:
        with pytest.raises(RecordingError, match="out of step.*no frame has been read yet"):
            arm.descend_until_contact(0.05, 0.5, 15.0)  # before any frame
        cam.read()
        arm.descend_until_contact(0.05, 0.5, 15.0)
        with pytest.raises(RecordingError, match=f"{small_store}: .*out of step.*after record 1,"):
            arm.descend_until_contact(0.05, 0.5, 15.0)
        # A frame that is read and not poked (the loop swapped bins instead) is passed over, not queued.
        cam.read()
        last = cam.read()
        assert arm.descend_until_contact(0.05, 0.5, 15.0).ground_truth["replayed_uid"] == last.ground_truth["uid"]


def test_separate_configs_do_not_share(small_store):  # noqa: F811
    cam = build_camera(replay_config(small_store))
    arm = build_arm(replay_config(small_store))
    with cam, arm:
        cam.read()
        cam.read()
        assert arm.descend_until_contact(0.05, 0.5, 15.0).ground_truth["replayed_uid"] is not None
        assert arm.tape is not cam.tape
