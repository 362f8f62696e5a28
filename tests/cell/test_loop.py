"""The pick loop's state machine and labels, on instant drivers (no physics: the controller alone)."""

import numpy as np
import pytest

from cell.frame_capture import CameraFault
from cell.policy import AboveFloorPolicy, RandomPolicy
from cell.safety import SafetyLimits
from drivers.base import ProtectiveStop
from kinematics import Intrinsics, invert_transform, transform_points


def test_labels_come_from_fk_of_the_contact_joint_angles(loop):
    for _ in range(15):
        loop.attempt()
    loop.writer.flush()
    recs = list(loop.store.records())
    assert len(recs) >= 10
    T_cam_base = invert_transform(loop.T_base_cam)
    for r in recs:
        contact = loop.robot.tooltip_position(np.asarray(r.q))
        assert np.allclose(contact, r.contact) and abs(contact[2] - r.z) < 1e-12
        cam = Intrinsics.from_dict(r.intrinsics)
        p_cam = transform_points(T_cam_base, contact)
        assert abs(p_cam[2] - r.z_cam) < 1e-9
        assert np.allclose(cam.project(p_cam[None])[0], r.g, atol=1e-6)
        # The instant cup compresses by the configured amount: label = true surface - compression.
        assert r.gt_z_cam - r.z_cam == pytest.approx(-loop.cfg.gripper.compression, abs=1e-6)
        # The vacuum builds for sim.vacuum_rise_s after the touch: the instant cup bottoms out first, and the
        # seal (on a box, never on the floor) shows during the seal wait, so y is 1 on a force stop too.
        floor = loop.cfg.bins.pick.pose.xyz[2]
        assert r.reason in ("vacuum_seal", "force") and r.y == (r.extra["surface_z"] > floor + 1e-9)


def test_bins_swap_once_the_pick_bin_is_carried_empty(loop):
    world = loop.hw.arm.world
    n = len(world.items["A"])
    for _ in range(200):
        loop.attempt()
        if loop.state.swaps:
            break
    assert loop.state.swaps == 1 and loop.state.pick_bin == "B"
    # Each success carried one item over; the swap came from the depth check or a run of failures.
    assert len(world.items["B"]) == loop.state.successes and len(world.items["A"]) + loop.state.successes == n
    assert loop.state.successes > 0
    assert ("swap", {"pick_bin": "B", "swaps": 1}) in loop.events


def test_empty_by_consecutive_failures(loop, instant_config):
    loop.cfg = instant_config.model_copy(update={"empty_bin": instant_config.empty_bin.model_copy(
        update={"detection": "failures", "after_failures": 3})})
    loop.hw.arm.world.items["A"] = []  # nothing to pick: every attempt fails on the floor
    results = [loop.attempt() for _ in range(4)]
    assert [r is None for r in results] == [False, False, False, True]
    assert loop.state.pick_bin == "B"


def test_policies_stay_inside_the_bin_clear_of_walls(loop):
    frame = loop.capture()
    box = SafetyLimits(loop.cfg).bins["A"]
    for policy in (RandomPolicy(0.03, seed=1), AboveFloorPolicy(0.03, 0.01, seed=1)):
        for _ in range(50):
            g = policy.choose(frame, box, loop.T_base_cam)
            assert np.all(g.target[:2] >= box.lo[:2] + 0.03 - 1e-9) and np.all(g.target[:2] <= box.hi[:2] - 0.03 + 1e-9)
    above = [AboveFloorPolicy(0.03, 0.01, seed=s).choose(frame, box, loop.T_base_cam).target[2] for s in range(30)]
    rand = [RandomPolicy(0.03, seed=s).choose(frame, box, loop.T_base_cam).target[2] for s in range(30)]
    assert np.mean(np.array(above) > 0.01) > np.mean(np.array(rand) > 0.01)


def test_camera_timeouts_retry_then_fault(loop):
    loop.hw.camera.inject_timeouts(2)
    assert loop.attempt() is not None  # 2 timeouts < 1 + 3 retries
    assert sum(e == "camera_timeout" for e, _ in loop.events) == 2
    loop.reuse.forget()  # the next poke captures (a missed poke's frame would spare it the camera)
    loop.hw.camera.inject_timeouts(10)
    with pytest.raises(CameraFault, match="4 tries"):
        loop.attempt()


def test_a_protective_stop_raises_with_nothing_stored(loop):
    loop.writer.flush()
    n = len(loop.store)
    loop.hw.arm.inject_protective_stop()
    with pytest.raises(ProtectiveStop):
        loop.attempt()
    loop.writer.flush()
    assert len(loop.store) == n
    loop.hw.arm.recover()
    assert loop.attempt() is not None
    loop.writer.flush()
    assert len(loop.store) == n + 1
