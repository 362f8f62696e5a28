"""The closed-loop bench's bookkeeping (cell/evaluation/closed_loop_bench.py, bench/closed_loop.py) on a few pokes of the
simulated cell at the real cell's speeds, driven by a ground-truth oracle in place of a trained model."""

import statistics

import pytest

from cell.evaluation.bench_collect import item_file
from cell.evaluation.closed_loop_bench import (
    GroundTruthOracle,
    LoopRun,
    Mode,
    real_speeds,
    run_sim_loop,
    sim_loop_config,
    summarise,
)
from cell.evaluation.closed_loop_figures import standoff_audit_figure

pytest.importorskip("mujoco")

TINY = Mode("test", camera_px=64, n_items=(12, 16))


def run(tmp_path, name, guided, oracle, pokes, seed=5, overrides=None):
    # Pokes on items (above_floor), so that the fast part has a surface to meet; at policy.wall_margin the cup's rim
    # clears a wall by more than descent.approach.wall_clearance, so none is refused for the wall.
    cfg = sim_loop_config(TINY, item_file("consumer"), tmp_path / name, seed, guided=guided, kind="above_floor",
                          overrides=overrides)
    return cfg, run_sim_loop(cfg, tmp_path / name, pokes, oracle, "oracle", lambda msg: None, name)


def test_every_overshoot_of_an_oracle_too_low_is_counted(tmp_path):
    # A stand-off 2 cm under the highest surface the oracle (sigma 1 mm) and the sensor see under the cup (k 0, margin
    # -2 cm, which check-config refuses): the fast part meets every item. (An oracle 3 cm too deep no longer does: the
    # sensor's readings of the item under the cup bound the stand-off.)
    cfg, loop_run = run(tmp_path, "biased", True, GroundTruthOracle(sigma=0.001), 6,
                        overrides={"descent.approach.k": 0.0, "descent.approach.margin": -0.02})
    s = summarise(loop_run)
    assert s["guided"] >= 2 and s["overshoots"] >= 1, s
    # The loop's counter, the records' flags and the labels (FK at contact at or above the stand-off) agree, but for
    # the sim's injected force faults (early_retract), which the labels' count leaves out: a false reading stopped those.
    faults = sum(bool((p["approach"] or {}).get("overshoot") and p["early_retract"]) for p in loop_run.pokes)
    assert s["overshoots"] == s["loop_overshoots"] == s["overshoots_by_label"] + faults == s["overshoots_fast"], s
    assert s["overshoots_by_truth"] == s["overshoots"], s  # the sim's true surface: above the stand-off every time
    # The stand-off audit's picture counts the same overshoots from the store.
    audit = standoff_audit_figure({"biased": tmp_path / "biased"}, tmp_path / "audit.png", "test")["biased"]
    assert audit["guided"] == s["guided"] and audit["overshoots"] == s["overshoots"] and audit["min_clearance_mm"] < 0
    assert (tmp_path / "audit.png").stat().st_size > 10_000
    assert s["overshoot_speeds"] == [cfg.descent.approach.speed] and s["overshoot_above_standoff_mm_max"] > 0
    assert not loop_run.errors  # at 0.25 m/s the arm presses ~90 N into the item: under its 150 N force limit
    # (Over it, at 0.5 m/s, the sim arm protective-stops: tests/cell/test_guided_approach.py::test_the_sim_arm_...)


def test_the_guided_approach_takes_less_simulated_cell_time_per_poke(tmp_path):
    # At the probe speed before issue 26, 0.03 m/s, where the slow descent crawls: at the shipped 0.08 m/s it takes
    # ~0.7 s from travel height, and a few guided pokes gain nothing over it (medians 4.18 against 4.17 s).
    speeds, probe = real_speeds(), {"descent.speed": 0.03}
    cfg, slow = run(tmp_path, "slow", False, GroundTruthOracle(), 6, overrides=probe)
    assert cfg.safety.max_speed == speeds["safety.max_speed"] and cfg.descent.speed == 0.03
    _, guided = run(tmp_path, "guided", True, GroundTruthOracle(sigma=0.002), 6, overrides=probe)
    s, g = summarise(slow), summarise(guided)
    for r in (slow, guided):  # every second of the sim clock is a poke's or a bin swap's
        assert sum(p["cell_s"] for p in r.pokes) + r.swap_seconds == pytest.approx(r.clock_span, abs=1e-9)
    # A slow descent crawls from travel height down to the rim at descent speed: in simulated seconds at least
    # clearance / descent speed per poke, far more than the wall time this host takes to simulate it.
    crawl = cfg.safety.clearance / cfg.descent.speed
    assert min(p["cell_s"] for p in slow.pokes) > crawl > 2 * max(p["wall_s"] for p in slow.pokes)
    # (The oracle knows the surface at the pixel, not where the cup's rim first meets it: at an item's edge it can
    # overshoot, which the records and the labels must then agree on.)
    assert s["guided"] == 0 and g["guided"] >= 2 and g["overshoots"] == g["overshoots_by_label"] == g["loop_overshoots"], g
    # Like with like: a success adds its carry and release (seconds), and after the first pokes the two worlds differ (the
    # guided arm spends other times, the pile settles otherwise), so which pokes succeed differs by chance: the median
    # of the failed pokes compares the approaches (of all 4, it would compare the success rates).
    def failed_median(r):
        return statistics.median([p["cell_s"] for p in r.pokes if not p["y"]])
    assert failed_median(guided) < failed_median(slow), (slow.pokes, guided.pokes)
    # The descent's share (the rest is travel, capture and seal wait, whatever the approach): part of every poke,
    # and shorter guided.
    assert all(0 < p["descent_s"] < p["cell_s"] for r in (slow, guided) for p in r.pokes), (slow.pokes, guided.pokes)
    assert g["median_descent_s"] < s["median_descent_s"], (s, g)
    assert s["median_rest_s"] == pytest.approx(statistics.median(p["cell_s"] - p["descent_s"] for p in slow.pokes))


def _guided_poke(z, true_surface, early_retract, standoff=0.18):
    return {"cell_s": 5.0, "descent_s": 1.0, "wall_s": 1.0, "y": 0, "reason": "force", "z": z, "z_cam": 0.8,
            "gt_z_cam": None, "gt_contact_z": true_surface, "early_retract": early_retract,
            "approach": {"guided": True, "standoff_z": standoff, "overshoot": False, "contact_speed": 0.03}}


def test_a_force_fault_at_the_probes_start_is_told_apart_from_an_overshoot():
    # The sim's faulty force reading (early_retract) can stop the probe at once: the label is then the stand-off
    # itself, with the true surface 10 mm below it. Only a surface truly above the stand-off is an overshoot.
    pokes = [_guided_poke(0.18, 0.170, True), _guided_poke(0.150, 0.1545, False), _guided_poke(0.1850, 0.1895, False)]
    s = summarise(LoopRun(pokes, 0.0, 15.0, guided=3, overshoots=0, errors=[]))
    assert s["overshoots_by_label"] == 1 and s["overshoots_by_truth"] == 1 and s["early_retracts_guided"] == 1, s
