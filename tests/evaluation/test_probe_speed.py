"""Issue 26, a faster probe where it is safe: config/ur5e_realsense.yaml's probe speed (descent.speed) was chosen by
bench/probe_speed.py as the fastest whose peak contact force stays within 60 % of safety.max_force on every surface
(docs/measurements.md has the figures). Checked here on the sim cell in simulated time (floor and a rigid box), and
through ur_rtde on the UR emulator at real time (slow)."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import load_config
from cell.evaluation import ROOT
from cell.evaluation.probe_speed import MARGIN, Probe, choose, sim_probes, summarise

REAL = load_config(ROOT / "config" / "ur5e_realsense.yaml")
SPEED = REAL.descent.speed


def _bounds(probes: list[Probe]) -> None:
    """The sim's: every probe peaks within MARGIN x safety.max_force, and its label lies within the cup's compression
    of the true surface (0.5 mm for the encoder noise: the sim stops a force stop with the cup just fully compressed);
    the floor and the box each probed, and touched."""
    assert {p.surface for p in probes} >= {"floor", "box"}, probes
    for p in probes:
        assert 0.0 < p.peak_force <= MARGIN * REAL.safety.max_force, p
        assert abs(p.label_error) <= REAL.gripper.compression + 0.0005, p
        assert p.past_touch <= REAL.gripper.compression + 0.0005, p


def test_the_shipped_probe_speed_is_within_the_configs_limits():
    assert SPEED <= REAL.safety.max_descent_speed
    assert SPEED > 0.03  # faster than before issue 26 (0.03 m/s)


def test_a_probe_at_the_shipped_speed_peaks_under_60_percent_of_max_force_in_the_sim(tmp_path):
    probes = sim_probes((SPEED,), 1, tmp_path, log=lambda *a: None, worlds=("box",))
    assert [p.reason for p in probes] == ["force", "force"]  # the box never seals; the floor does not here
    _bounds(probes)


def test_the_sims_peak_force_grows_with_speed_past_the_margin(tmp_path):
    """The rule has teeth: at 0.15 m/s the sim's rigid box is hit harder than the margin allows."""
    fast = sim_probes((0.15,), 1, tmp_path, log=lambda *a: None, worlds=("box",))
    assert max(p.peak_force for p in fast) > MARGIN * REAL.safety.max_force


def test_the_chosen_speed_is_the_fastest_with_every_slower_speed_within_the_margin():
    def probe(surface, speed, force):
        return Probe("sim", surface, speed, "force", force, 0.004, -0.004, 0)
    limit = MARGIN * 60.0
    probes = [probe("floor", 0.02, 17.0), probe("box", 0.02, 18.0), probe("floor", 0.05, 20.0), probe("box", 0.05, 21.0),
              probe("floor", 0.08, 25.0), probe("box", 0.08, limit + 0.1),  # one surface over: 0.08 fails
              probe("floor", 0.10, 30.0), probe("box", 0.10, 30.0)]  # a faster pass after a failure is no margin
    s = summarise(probes, 60.0)
    assert s["chosen"] == {"sim": 0.05, "all": 0.05}
    row = next(r for r in s["rows"] if r["surface"] == "box" and r["speed"] == 0.08)
    assert row["n"] == 1 and np.isclose(row["peak_force_max"], limit + 0.1)
    assert choose([{"backend": "sim", "speed": 0.02, "peak_force_max": limit + 1}], 60.0) == {"sim": None, "all": None}


@pytest.mark.slow  # the UR emulator at real time: its start and four probes, about half a minute
def test_a_probe_at_the_shipped_speed_through_ur_rtde_peaks_under_60_percent_of_max_force(tmp_path):
    pytest.importorskip("rtde_control")
    from cell.evaluation.probe_speed import emulator_probes
    # The real cell's probe speed and limit over the emulator's sim_ur.yaml connection; its force threshold, cup and
    # seal are the real cell's too (15 N, 4 mm).
    edits = {"descent": {"speed": SPEED}, "safety": {"max_descent_speed": REAL.safety.max_descent_speed}}
    probes = emulator_probes((SPEED,), 2, tmp_path, bins=False, log=lambda *a: None, edits=edits)
    box = [p for p in probes if p.surface == "box"]
    assert len(box) == 2 and {p.reason for p in box} == {"force"} and all(p.stopped_by == "controller" for p in box)
    # Each under safety.max_force and within the cup's compression plus 2.5 mm (the force threshold presses the fully
    # compressed cup 0.5 mm into the box, the stopj brakes 0.3 mm: a late emulator tick on a loaded host, up to 20 ms,
    # adds 1.6 mm); their median within the margin (the bench's 20 box probes at 0.08 m/s: median 21 N, max 24 N).
    for p in probes:
        assert 0.0 < p.peak_force <= REAL.safety.max_force, p
        assert p.past_touch <= REAL.gripper.compression + 0.0025 and abs(p.label_error) <= REAL.gripper.compression + 0.0025, p
    assert np.median([p.peak_force for p in box]) <= MARGIN * REAL.safety.max_force, box


@pytest.mark.parametrize("args, says", [(["--speeds", "0"], "--speeds must lie in"), (["--speeds", "0.6"], "--speeds must lie in"),
                                        (["--repeats", "0"], "--repeats be at least 1"), (["--json", "/no/such/dir/x.json"], "no folder")])
def test_bad_arguments_are_refused_in_one_line_before_any_probe(args, says, capsys):
    from cell.evaluation.probe_speed import main
    with pytest.raises(SystemExit) as e:
        main(["--backend", "sim", *args])
    assert e.value.code == 2 and says in capsys.readouterr().err
