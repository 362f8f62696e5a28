"""The frame a missed poke leaves for the next one (cell/frame_reuse.py), on the instant cell."""

import numpy as np
import pytest

from cell.policy import Grasp


def reuse_loop(loop, instant_config, max_reuse=3, radius=0.08, items=None):
    """`loop` with arm.reuse_* set, an empty-bin check by failures only (a bin of misses is never called empty),
    and the camera's reads and the moves to the camera-clear pose counted."""
    c = instant_config
    loop.cfg = c.model_copy(update={
        "arm": c.arm.model_copy(update={"reuse_after_miss": max_reuse, "reuse_radius": radius}),
        "empty_bin": c.empty_bin.model_copy(update={"detection": "failures", "after_failures": 1000})})
    if items is not None:
        loop.hw.arm.world.items["A"] = items
    loop.clears = 0
    go_clear = loop.go_clear

    def counted():
        loop.clears += 1
        go_clear()
    loop.go_clear = counted
    return loop


def records(loop):
    loop.writer.flush()
    return list(loop.store.records())


def test_a_missed_pokes_frame_serves_the_next_pokes_away_from_it_and_their_records_say_so(loop, instant_config):
    loop = reuse_loop(loop, instant_config, max_reuse=3, items=[])  # nothing to pick: every poke misses on the floor
    reads = loop.hw.camera.n
    for _ in range(12):
        assert loop.attempt() is not None
    recs = records(loop)
    used = [r.extra["frame_reused"] for r in recs]
    frames = [r.extra["frame_number"] for r in recs]
    assert max(used) <= 3 and used.count(0) >= 3 and sum(u > 0 for u in used) >= 3, used
    # One capture (and one move to the camera-clear pose) per fresh frame, none for a reused one.
    assert loop.hw.camera.n - reads == used.count(0) and loop.clears == used.count(0)
    for i, r in enumerate(recs):
        if used[i]:
            assert frames[i] == frames[i - 1] and used[i] == used[i - 1] + 1
            a, b = r.arrays(), recs[i - 1].arrays()
            assert np.array_equal(a["rgb"], b["rgb"]) and np.array_equal(a["depth"], b["depth"])
            # ... and it went down at least reuse_radius from every poke made on the frame before it.
            earlier = np.array([recs[j].contact[:2] for j in range(i - used[i], i)])
            assert np.min(np.linalg.norm(earlier - np.asarray(r.contact[:2]), axis=1)) >= 0.08 - 0.005
        else:
            assert i == 0 or frames[i] > frames[i - 1]


def test_without_reuse_every_poke_has_its_own_frame(loop, instant_config):
    loop = reuse_loop(loop, instant_config, max_reuse=0, items=[])
    for _ in range(5):
        loop.attempt()
    recs = records(loop)
    assert [r.extra["frame_reused"] for r in recs] == [0] * 5
    assert len({r.extra["frame_number"] for r in recs}) == 5 and loop.clears == 5


def test_a_grasp_near_an_earlier_poke_gets_a_fresh_frame(loop, instant_config):
    loop = reuse_loop(loop, instant_config, max_reuse=3, items=[])
    policy = loop.policy

    class SamePlace:  # the policy's first grasp, every time
        first = None

        def choose(self, *a, **k):
            g = policy.choose(*a, **k)
            self.first = self.first or g
            return Grasp(self.first.pixel, self.first.target, self.first.from_sensor, self.first.policy)
    loop.policy = SamePlace()
    for _ in range(4):
        loop.attempt()
    recs = records(loop)
    assert [r.extra["frame_reused"] for r in recs] == [0] * 4 and loop.clears == 4


def test_a_carry_forgets_the_frame(loop, instant_config):
    loop = reuse_loop(loop, instant_config, max_reuse=3)  # six boxes: the instant cup seals on any of them
    for _ in range(30):
        rec = loop.attempt()
        if rec is not None and rec["carried"]:
            break
    else:
        pytest.fail("no carry in 30 pokes")
    assert loop.reuse.frame(loop.cfg.arm, loop.state.pick_bin) is None
    reads = loop.hw.camera.n
    loop.attempt()
    assert loop.hw.camera.n > reads and records(loop)[-1].extra["frame_reused"] == 0


@pytest.mark.parametrize("between", ["park", "swap", "new_episode"])
def test_a_park_a_swap_or_a_refill_forgets_the_frame(loop, instant_config, between):
    loop = reuse_loop(loop, instant_config, max_reuse=3, items=[])
    loop.attempt()  # a miss: its frame is left
    assert loop.reuse.frame(loop.cfg.arm, loop.state.pick_bin) is not None
    {"park": loop.park, "swap": loop.swap_bins, "new_episode": lambda: loop.new_episode("A")}[between]()
    assert loop.reuse.frame(loop.cfg.arm, loop.state.pick_bin) is None
    reads = loop.hw.camera.n
    loop.attempt()
    assert loop.hw.camera.n > reads and records(loop)[-1].extra["frame_reused"] == 0
