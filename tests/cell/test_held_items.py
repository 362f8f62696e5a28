"""Held items (issue 25, 4): an item on the cup is let go of only over a bin, and a drop on the carry is recorded."""

import numpy as np
import pytest

from drivers.base import Disconnected, ItemHeld, SafetyViolation


def carrying(loop) -> bool:
    return loop.hw.gripper.has_seal() and loop.hw.arm.held is not None


def fail_mid_carry(loop, fail_after_half: bool, fail_every_move_after: bool = False):
    """The arm's carry (a sideways move with an item on the cup) stops half way with a driver error; with
    `fail_every_move_after`, every later motion fails too (the arm cannot move at all)."""
    arm = loop.hw.arm
    move_to, move_joints = arm.move_to, arm.move_joints
    state = {"failed": False}

    def faulty_move_to(pose, speed, acceleration):
        if state["failed"] and fail_every_move_after:
            raise Disconnected("the controller is gone")
        start = arm.pose[:3, 3]
        sideways = np.linalg.norm(pose[:2, 3] - start[:2]) > 0.05
        if carrying(loop) and sideways and not state["failed"]:
            half = pose.copy()
            half[:3, 3] = (start + pose[:3, 3]) / 2 if fail_after_half else start
            move_to(half, speed, acceleration)
            state["failed"] = True
            raise Disconnected("the network dropped mid-carry")
        move_to(pose, speed, acceleration)

    def faulty_move_joints(q, speed, acceleration):
        if state["failed"] and fail_every_move_after:
            raise Disconnected("the controller is gone")
        move_joints(q, speed, acceleration)

    arm.move_to, arm.move_joints = faulty_move_to, faulty_move_joints
    return state


def poke_until_the_fault(loop, state):
    for _ in range(40):
        try:
            loop.attempt()
        except Disconnected:
            assert state["failed"]
            return
    pytest.fail("no carry in 40 pokes")


def test_a_driver_error_mid_carry_puts_the_item_down_over_a_bin(loop):
    world = loop.hw.arm.world
    n = sum(len(v) for v in world.items.values())
    state = fail_mid_carry(loop, fail_after_half=True)
    poke_until_the_fault(loop, state)
    x, y = loop.hw.arm.pose[:2, 3]
    assert world.bin_at(x, y) is None and carrying(loop)  # stopped between the bins, the item on the cup
    loop.park()  # what the daemon does on a driver error
    assert world.fallen == [] and sum(len(v) for v in world.items.values()) == n  # into a bin, not on the floor
    assert not loop.hw.gripper.has_seal() and not loop.holding
    put = [k for e, k in loop.events if e == "put_down"]
    assert put and put[-1]["bin"] == loop.state.place_bin


def test_an_arm_that_cannot_move_keeps_holding_the_item(loop):
    world = loop.hw.arm.world
    state = fail_mid_carry(loop, fail_after_half=True, fail_every_move_after=True)
    poke_until_the_fault(loop, state)
    with pytest.raises(ItemHeld, match="an item is held on the cup .* with the vacuum on"):
        loop.park()
    assert carrying(loop) and world.fallen == []  # still on the cup, for a person to take off
    assert any(e == "item_held" for e, _ in loop.events)


def test_a_refused_carry_releases_the_item_back_over_the_pick_bin(loop):
    """A safety refusal of the carry itself (the guard stopped it before it began): back over the pick bin."""
    world = loop.hw.arm.world
    arm = loop.hw.arm
    move_to = arm.move_to

    def refuse_the_carry(pose, speed, acceleration):
        if carrying(loop) and world.bin_at(*pose[:2, 3]) == loop.state.place_bin:
            raise SafetyViolation("move_to: refused")
        move_to(pose, speed, acceleration)

    arm.move_to = refuse_the_carry
    for _ in range(40):
        try:
            loop.attempt()
        except SafetyViolation:
            break
    else:
        pytest.fail("no carry in 40 pokes")
    loop.park()
    assert world.fallen == [] and not loop.hw.gripper.has_seal()
    assert [k for e, k in loop.events if e == "put_down"][-1]["bin"] == loop.state.pick_bin


def test_a_vacuum_lost_mid_carry_is_recorded_as_a_drop(loop):
    arm, grip = loop.hw.arm, loop.hw.gripper
    move_to = arm.move_to

    def leaky(pose, speed, acceleration):
        sideways = np.linalg.norm(pose[:2, 3] - arm.pose[:2, 3]) > 0.05
        move_to(pose, speed, acceleration)
        if carrying(loop) and sideways:  # the seal gives on the way: the item falls off the cup
            arm.world.fallen.append(arm.held)
            arm.held, grip.sealed = None, False

    arm.move_to = leaky
    for _ in range(40):
        if (rec := loop.attempt()) is not None and rec["carried"]:
            break
    loop.writer.flush()
    last = list(loop.store.records())[-1]
    assert last.extra["carried"] is True and last.extra["dropped"] is True
    assert any(e == "dropped" for e, _ in loop.events)
    arm.move_to = move_to
    for _ in range(40):
        if (rec := loop.attempt()) is not None and rec["carried"]:
            break
    loop.writer.flush()
    assert list(loop.store.records())[-1].extra["dropped"] is False  # a carry that arrived


def test_the_held_items_mass_is_in_the_payload_while_it_is_held(loop):
    """The instant cup cannot weigh its item: gripper.item_mass_kg goes into the payload from the lift to the release."""
    arm = loop.hw.arm
    move_to, seen = arm.move_to, []

    def watch(pose, speed, acceleration):
        seen.append((carrying(loop), arm.held_kg))
        move_to(pose, speed, acceleration)

    arm.move_to = watch
    for _ in range(40):
        if (rec := loop.attempt()) is not None and rec["carried"]:
            break
    assert (True, loop.cfg.gripper.item_mass_kg) in seen  # the carry
    assert all(kg == 0.0 for held, kg in seen if not held)  # every move without an item: the tool alone
    assert arm.held_kg == 0.0


def test_the_simulated_cup_knows_its_items_mass():
    from sim_drivers.sim_robot import SimGripper

    class World:
        items = [type("Item", (), {"mass": 0.37})()]

    g = SimGripper.__new__(SimGripper)
    g.world, g.sealed_on = World(), None
    assert g.held_mass() is None
    g.sealed_on = 0
    assert g.held_mass() == pytest.approx(0.37)
    g.sealed_on = -1  # sealed on a bin's floor: nothing held
    assert g.held_mass() is None


def test_a_protective_stop_mid_carry_holds_the_item_until_a_person_resumes(tmp_path):
    """Through the daemon: the stop pauses the cell with the item on the cup (vacuum on) and says so; `cell resume`
    recovers and puts it down over a bin before the cell runs on."""
    import os
    import threading

    from cell.config import load_config
    from cell.control import request
    from cell.daemon import Daemon
    from cell.hardware import build_hardware
    from conftest import instant_dict, wait_for, write_config
    from drivers.base import ProtectiveStop

    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    hw = build_hardware(cfg)
    arm, world = hw.arm, hw.arm.world
    move_to, stopped = arm.move_to, []

    def stop_mid_carry(pose, speed, acceleration):
        start = arm.pose[:3, 3]
        if hw.gripper.has_seal() and arm.held is not None and np.linalg.norm(pose[:2, 3] - start[:2]) > 0.05 \
                and not stopped:
            half = pose.copy()
            half[:3, 3] = (start + pose[:3, 3]) / 2
            move_to(half, speed, acceleration)
            stopped.append(half[:3, 3])
            arm.stopped = True
            raise ProtectiveStop("protective stop (injected mid-carry)")
        move_to(pose, speed, acceleration)

    arm.move_to = stop_mid_carry
    d = Daemon(cfg, hardware=hw, status_stream=open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        wait_for(lambda: d.state == "paused", what="paused by the stop mid-carry")
        reason = request(d.data_dir, "status")["reason"]
        assert "protective stop" in reason and "item is held on the cup with the vacuum on" in reason
        assert hw.gripper.has_seal() and arm.held is not None and world.fallen == []
        assert world.bin_at(*stopped[0][:2]) is None  # it stopped between the bins
        request(d.data_dir, "resume")
        wait_for(lambda: d.state == "running" and d.session_picks >= 2, what="running again")
        assert world.fallen == [] and not d.loop.holding
    finally:
        request(d.data_dir, "stop")
        t.join(10)
    assert world.fallen == []


def test_the_guard_keeps_a_held_item_over_the_rims(instant_config):
    """The tooltip alone may cross between the bins just over the rims; with an item hanging gripper.max_item_height
    below the cup it may not, and over a bin it may go down into it."""
    from cell.safety import SafetyLimits

    lim = SafetyLimits(instant_config)
    h = instant_config.gripper.max_item_height
    low = lim.rim_z + h / 2  # the tooltip over the rim, the item's bottom under it
    a, b = np.array([0.45, -0.2, low]), np.array([0.45, 0.2, low])
    lim.check_segment(a, b, "carry")  # nothing held: fine
    lim.holding = True
    with pytest.raises(SafetyViolation, match="held item .* below the bins' rim"):
        lim.check_segment(a, b, "carry")
    lim.check_segment(np.array([0.45, 0.2, lim.travel_z]), np.array([0.45, 0.2, 0.05]), "into the place bin")
    lim.check_segment(np.array([0.45, -0.2, lim.travel_z]), np.array([0.45, 0.2, lim.travel_z]), "carry at travel height")
