"""A poke cut short by its descent's timeout is a label (y = 0, reason timeout) and is stored, even when
the step after it fails (the UR driver times a descent by the speed slider and ends it with reason
TIMEOUT when the slider holds the arm; the lift then refuses the slider at 0). Instant drivers."""

import dataclasses

import pytest

from drivers.base import DriverTimeout, StopReason


def test_a_poke_cut_short_by_a_timeout_is_stored_with_reason_timeout(loop, monkeypatch):
    arm = loop.hw.arm
    descend, move_to = arm.descend_until_contact, arm.move_to
    state = {"timed_out": False}

    def timing_out(speed, max_travel, force_threshold, gripper=None):
        res = descend(speed, min(max_travel, 0.01), force_threshold, gripper)  # stopped in mid-air
        state["timed_out"] = True
        return dataclasses.replace(res, reason=StopReason.TIMEOUT)

    def slider_at_zero(*args, **kwargs):
        if state["timed_out"]:
            raise DriverTimeout("move_to: the speed slider is at 0 %")
        return move_to(*args, **kwargs)

    monkeypatch.setattr(arm, "descend_until_contact", timing_out)
    monkeypatch.setattr(arm, "move_to", slider_at_zero)
    loop.writer.flush()
    n = len(loop.store)
    with pytest.raises(DriverTimeout, match="slider"):
        loop.attempt()
    loop.writer.flush()
    recs = list(loop.store.records())
    assert len(recs) == n + 1
    r = recs[-1]
    assert r.reason == "timeout" and r.y == 0 and "slider" in r.extra["interrupted"]
    assert loop.state.picks == 1 and any(e == "pick" and k.get("interrupted") for e, k in loop.events)
