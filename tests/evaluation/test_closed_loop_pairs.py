"""The closed-loop bench's paired comparison (cell/evaluation/closed_loop_pairs.py): a run's decisions recorded and
replayed on an identically seeded simulated cell, so that slow and guided motion meet the same targets."""

import numpy as np
import pytest

from cell.evaluation.bench_collect import item_file
from cell.evaluation.closed_loop_bench import GroundTruthOracle, Mode, run_sim_loop, sim_loop_config
from cell.evaluation.closed_loop_pairs import ReplayMismatch, Tape, paired_speedup, pairs, ratio_interval, record, replay

pytest.importorskip("mujoco")

TINY = Mode("test", camera_px=64, n_items=(12, 16))
ON_ITEMS = {"descent.approach.wall_clearance": 0.01}  # guided near the walls too


def run(tmp_path, name, guided, setup, pokes=4, stop=None):
    cfg = sim_loop_config(TINY, item_file("consumer"), tmp_path / name, 5, guided=guided, kind="random", overrides=ON_ITEMS)
    return run_sim_loop(cfg, tmp_path / name, pokes, GroundTruthOracle(sigma=0.002), "oracle", lambda msg: None, name,
                        stop, setup)


def test_a_replay_pokes_the_recorded_targets_and_the_same_motion_gives_the_same_run(tmp_path):
    tape = Tape()
    slow = run(tmp_path, "slow", False, lambda loop: record(loop, tape))
    grasps = tape.grasps()
    assert [g["pixel"] for g in grasps] == [p["cmd"] for p in slow.pokes] and len(grasps) == 4
    assert sum("empty" in e for e in tape.events) >= len(grasps)  # a verdict before every grasp
    path = tmp_path / "tape.json"
    tape.save(path, pokes=slow.pokes)
    tape, saved = Tape.load(path)
    assert saved["pokes"] == slow.pokes  # JSON keeps the floats exactly: pixels pair by equality

    def again(name, guided):
        return run(tmp_path, name, guided, lambda loop: replay(loop, tape), pokes=10,
                   stop=lambda pokes: tape.pos >= len(tape.events))
    # The slow motion replayed on an identically seeded world is the same run, second for second: the pairing is
    # sound (nothing but the motion can differ in the guided replay).
    same = again("same", False)
    assert [p["cmd"] for p in same.pokes] == [p["cmd"] for p in slow.pokes]
    assert [p["cell_s"] for p in same.pokes] == pytest.approx([p["cell_s"] for p in slow.pokes], abs=1e-9)
    assert [(p["y"], p["reason"], p["z"]) for p in same.pokes] == [(p["y"], p["reason"], p["z"]) for p in slow.pokes]
    # The guided replay: the same targets, in order, the guided approach taking some of them faster.
    guided = again("guided", True)
    assert [p["cmd"] for p in guided.pokes] == [p["cmd"] for p in slow.pokes]
    assert all(p["policy"] == "random" for p in guided.pokes)  # the recorded policy's, not the replay's
    r = paired_speedup(slow.pokes, guided.pokes, n_boot=200)
    assert r["n"] == 4 and r["unpaired"] == 0 and r["guided"] >= 1, r
    assert r["median_descent_guided_s"] < r["median_descent_slow_s"], r
    assert r["speedup"] == pytest.approx(r["median_slow_s"] / r["median_guided_s"])


class _Loop:
    """What replay touches of a PickLoop: its empty-bin check, its policy, and the pick bin."""

    class state:
        pick_bin = "A"

    def check_empty(self, frame):
        raise AssertionError("a replaying loop must not run its own empty-bin check")

    policy = None


def test_a_replay_takes_the_recorded_swaps_and_refuses_a_decision_out_of_turn():
    tape = Tape([{"empty": True}, {"empty": False},
                 {"grasp": {"pixel": [3.5, 4.0], "target": [0.1, 0.2, 0.3], "from_sensor": True, "policy": "random",
                            "bin": "B"}}])
    loop = _Loop()
    replay(loop, tape)
    assert loop.check_empty(None) is True and loop.check_empty(None) is False
    with pytest.raises(ReplayMismatch, match="bin B"):  # the replaying loop did not swap where the recorded one did
        loop.policy.choose(None, None, None)
    loop.state.pick_bin = "B"
    tape.pos = 2
    g = loop.policy.choose(None, None, None)
    assert g.pixel == (3.5, 4.0) and np.allclose(g.target, [0.1, 0.2, 0.3]) and g.policy == "random"
    with pytest.raises(ReplayMismatch, match="used up"):
        loop.check_empty(None)
    tape.pos = 2
    with pytest.raises(ReplayMismatch, match="asked for a empty"):
        loop.check_empty(None)


def _poke(cmd, cell_s, y=0, reason="force", z=0.1):
    return {"cmd": list(cmd), "cell_s": cell_s, "descent_s": cell_s / 2, "y": y, "reason": reason, "z": z,
            "approach": {"guided": cell_s < 8}}


def test_pokes_pair_by_their_pixel_and_a_poke_one_run_missed_stays_unpaired():
    slow = [_poke((1, 1), 9.0), _poke((2, 2), 10.0), _poke((1, 1), 9.5), _poke((3, 3), 8.0)]
    guided = [_poke((1, 1), 6.0), _poke((1, 1), 7.0, y=1), _poke((3, 3), 8.0)]  # (2, 2) hit a driver error
    ps = pairs(slow, guided)
    assert [(a["cell_s"], b["cell_s"]) for a, b in ps] == [(9.0, 6.0), (9.5, 7.0), (8.0, 8.0)]  # repeats pair in order
    r = paired_speedup(slow, guided, n_boot=200)
    assert r["n"] == 3 and r["unpaired"] == 1 and r["same_outcome"] == 2, r  # the second (1, 1) sealed one way only
    assert r["speedup"] == pytest.approx(9.0 / 7.0)


def test_the_ratio_interval_holds_the_ratio_and_pairing_narrows_it():
    rng = np.random.default_rng(0)
    base = rng.uniform(6, 12, 200)  # the points' own spread, shared by both motions at the same points
    slow, guided = base + 2.0, base + rng.normal(0, 0.1, 200)
    paired = ratio_interval(slow, guided, paired=True, n_boot=500)
    unpaired = ratio_interval(slow, guided, paired=False, n_boot=500)
    ratio = np.median(slow) / np.median(guided)
    assert paired[0] < ratio < paired[1] and unpaired[0] < ratio < unpaired[1]
    assert paired[1] - paired[0] < unpaired[1] - unpaired[0]
    assert ratio_interval([1.0], [2.0], paired=True) == [None, None]


def test_the_benchs_timing_pairs_the_slow_runs_points_and_reuses_only_what_matches(tmp_path):
    from cell.evaluation.closed_loop_bench import ClosedLoopBench, _paired_cell
    mode = Mode("test", camera_px=64, n_items=(12, 16), slow_pokes=3, guided_pokes=2, max_guided_run=4, bootstrap=100)
    said = []
    bench = ClosedLoopBench(mode, tmp_path / "out", 0, said.append, emulator=False)
    bench.predictor = lambda name: GroundTruthOracle(sigma=0.002)
    t = bench.timing("consumer")
    tape, rec = Tape.load(bench.out / "loop" / "consumer_slow_tape.json")
    assert [g["pixel"] for g in tape.grasps()] == [p["cmd"] for p in rec["pokes"]] and len(rec["pokes"]) == 3
    p = t["paired"]["pairs"]
    assert p["n"] == t["slow"]["n"] == t["paired"]["n"] == 3 and p["unpaired"] == 0, p
    assert t["speedup"] == pytest.approx(t["slow"]["median_s"] / t["guided"]["median_s"])
    lo, hi = t["speedup_ci"]
    assert lo <= t["speedup"] <= hi
    assert _paired_cell(t).startswith(f"{p['speedup']:.2f}x") and "(n=3)" in _paired_cell(t)
    # A rerun reuses all three; without the slow run's tape the slow run and its replay are made again, not the
    # guided run.
    said.clear()
    assert bench.timing("consumer")["paired"] == t["paired"]
    assert sum("reused" in m for m in said) == 3, said
    (bench.out / "loop" / "consumer_slow_tape.json").unlink()
    said.clear()
    bench.timing("consumer")
    assert [m.split("]")[1].split()[1] for m in said if "reused" in m] == ["guided"], said
