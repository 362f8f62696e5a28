"""Cell time: the daemon's rates on the cell's own clock (simulated time in sim, monotonic elsewhere) beside the
wall-clock rate, and the closed loop's guided share, in the status and in `cell status`."""

import io
import os
import threading
import time
from types import SimpleNamespace

import pytest

from cell.cli.main import main as cell_main
from cell.config import load_config
from cell.control import request
from cell.daemon import Daemon
from cell.hardware import Hardware, build_hardware
from conftest import daemon_status, instant_dict, sim_dict, wait_for, write_config


def run_daemon(cfg_dict, tmp_path, stream=None):
    cfg = load_config(write_config(tmp_path, cfg_dict))
    d = Daemon(cfg, hardware=build_hardware(cfg), status_stream=stream or open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    return d, t


def stop(d, t):
    if t.is_alive():
        request(d.data_dir, "stop")
        t.join(30)


@pytest.fixture
def paused_sim_daemon(tmp_path):
    """A daemon on the simulated cell, paused after a few picks, with each attempt's span of simulated time."""
    cfg = sim_dict()
    cfg["cell"]["data_dir"] = str(tmp_path / "data")
    cfg["retrain"]["enabled"] = False
    cfg["sim"]["n_items"] = [4, 6]
    d, t = run_daemon(cfg, tmp_path)
    spans = []
    attempt = d.loop.attempt

    def timed():  # the world's own time around each attempt, read here independently of the daemon
        t0 = d.hw.sim.world.time
        try:
            return attempt()
        finally:
            spans.append(d.hw.sim.world.time - t0)
    d.loop.attempt = timed
    t.start()
    try:
        wait_for(lambda: daemon_status(d.data_dir)["picks"] >= 3, 60.0, "three sim picks")
        request(d.data_dir, "pause")
        wait_for(lambda: daemon_status(d.data_dir)["state"] == "paused", 60.0, "the pause")
        yield d, spans
    finally:
        stop(d, t)


def test_sim_picks_per_cell_hour_is_picks_over_simulated_seconds(paused_sim_daemon):
    d, spans = paused_sim_daemon
    s = daemon_status(d.data_dir)
    assert d.hw.sim is not None and d.hw.clock() == d.hw.sim.world.time
    picks, cell_s = s["picks"], sum(spans)
    assert s["cell_seconds"] == pytest.approx(cell_s, rel=1e-9)
    assert s["picks_per_cell_hour"] == pytest.approx(picks * 3600 / cell_s, rel=1e-9)
    assert s["seconds_per_pick_cell"] == pytest.approx(cell_s / picks, rel=1e-9)
    assert 0.5 < s["seconds_per_pick_cell"] < 60  # a poke's motions, seal waits and frames in simulated seconds
    # The wall rate counts how fast this host simulates (and the start-up): a different figure.
    assert abs(s["picks_per_cell_hour"] - s["picks_per_hour"]) > 0.2 * s["picks_per_hour"]


def test_the_status_reports_the_guided_share_with_its_overshoots(paused_sim_daemon, capsys):
    d, _ = paused_sim_daemon
    s, st = daemon_status(d.data_dir), d.loop.state
    # No model yet: the slow descent (descent.approach.sensor_guided is off), or the sensor's guidance where it is on.
    assert (s["guided"], s["overshoots"], s["model_loaded"]) == (st.guided, st.overshoots, None)
    assert s["guided_share"] == pytest.approx(st.guided / st.picks)
    assert cell_main(["status", "--data", str(d.data_dir)]) == 0
    out = capsys.readouterr().out
    line = next(l for l in out.splitlines() if l.startswith("cell time: "))
    assert ("guided approaches" in line) == (st.guided > 0)
    # config/sim.yaml lets a missed poke's frame serve the next pokes (arm.reuse_after_miss): the line counts them.
    assert s["reused"] == st.reused and (st.reused > 0) == ("on a missed poke's frame" in line), (s, line)
    assert f"{s['picks_per_cell_hour']:,.0f} picks/cell-hour ({s['seconds_per_pick_cell']:.1f} s/pick)" in line

    st.guided, st.overshoots = 2, 1  # set by hand: the status reports the loop's counters
    d.model_loaded = "v3"
    s = wait_for(lambda: (r := daemon_status(d.data_dir))["guided"] == 2 and r, 60.0, "the guided count in the status")
    assert s["guided_share"] == pytest.approx(2 / st.picks) and s["overshoots"] == 1 and s["model_loaded"] == "v3"
    assert cell_main(["status", "--data", str(d.data_dir)]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("cell time: "))
    # (The wall rate goes down while the cell stands paused: only its place in the line is checked.)
    head, wall = line.split(", wall ")
    assert head == f"cell time: {s['picks_per_cell_hour']:,.0f} picks/cell-hour ({s['seconds_per_pick_cell']:.1f} s/pick)"
    reused = f"; on a missed poke's frame {st.reused / st.picks:.0%}" if st.reused else ""
    assert wall.split("/h; ")[1] == f"guided approaches {2 / st.picks:.0%} (1 overshoot){reused}"
    assert wall.split("/h")[0][0].isdigit()


def test_instant_cell_runs_on_the_host_clock(tmp_path):
    stream = io.StringIO()  # not a terminal: forced lines only (state changes, the stop)
    d, t = run_daemon(instant_dict(tmp_path / "data"), tmp_path, stream)
    t.start()
    try:
        wait_for(lambda: daemon_status(d.data_dir)["picks"] >= 3, 60.0, "instant picks")
        request(d.data_dir, "pause")
        s = wait_for(lambda: (r := daemon_status(d.data_dir))["state"] == "paused" and r, 60.0, "the pause")
    finally:
        stop(d, t)
    assert d.hw.sim is None
    # Host time: attempts take some of the wall time since start-up, never more.
    assert 0 < s["cell_seconds"] < s["uptime_s"]
    assert s["picks_per_cell_hour"] > s["picks_per_hour"] > 0
    assert "/cell-h, wall " in stream.getvalue()


def test_clock_is_monotonic_without_a_simulated_world():
    hw = Hardware(camera=None, arm=None, gripper=None)  # a real cell's drivers: no simulated world
    before = time.monotonic()
    now = hw.clock()
    assert before <= now <= time.monotonic()
    world = SimpleNamespace(time=12.5)
    assert Hardware(None, None, None, sim=SimpleNamespace(world=world)).clock() == 12.5
    world.time = 14.0  # simulated time passes only when the world says so
    assert Hardware(None, None, None, sim=SimpleNamespace(world=world)).clock() == 14.0


def test_the_status_gives_pokes_and_seals_per_cell_hour_over_the_stores_frame_stamps(paused_sim_daemon, capsys):
    from store import StoreReader
    d, spans = paused_sim_daemon
    # The writer stores the last record on its own thread, after the pause perhaps: until then the rates are
    # over the records before it.
    s = wait_for(lambda: (s := daemon_status(d.data_dir))["queued"] == 0 and s["recent"]["records"] == s["records"]
                 and s, 30.0, "the rates over every record written")
    r = s["recent"]
    with StoreReader.open(d.data_dir) as store:
        rows = store.rows(["y", "extra"])
    n = len(rows)
    assert r["records"] == n >= 3 and r["breaks"] == 0, r
    # Every gap between two records' frames is one poke: the earlier record's, sealed where its y is 1.
    assert r["pokes"] == n - 1 and r["seals"] == sum(row["y"] for row in rows[:-1]), r
    # Frame k is exposed during attempt k (or, captured ahead, during the carry of attempt k - 1), and the attempts
    # follow each other on the simulated clock: the frames span the attempts between the first and the last within
    # the first's and the last two's spans.
    between = sum(spans[: len(spans) - 1])
    assert between - spans[0] - spans[-2] <= r["cell_seconds"] <= between + spans[-1], (r, spans)
    assert r["pokes_per_cell_hour"] == pytest.approx(r["pokes"] * 3600 / r["cell_seconds"])
    assert r["seals_per_cell_hour"] == pytest.approx(r["seals"] * 3600 / r["cell_seconds"])
    assert cell_main(["status", "--data", str(d.data_dir)]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith(f"last {n} records: "))
    assert f"{r['pokes_per_cell_hour']:,.0f} pokes/cell-hour, {r['seals_per_cell_hour']:,.0f} seals/cell-hour" in line
