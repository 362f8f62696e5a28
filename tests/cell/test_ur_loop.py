"""The whole cell through the real UR driver: `cell run --config config/sim_ur.yaml` against the UR
controller emulator, whose arm pokes the MuJoCo bin world its camera renders. At least 20 picks are
stored, each labelled from the joint angles ur_rtde reported; a protective stop injected mid-run pauses
the loop, and `cell resume` clears it through the driver's recovery path."""

import json
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
import yaml

pytest.importorskip("rtde_control")
pytest.importorskip("mujoco")

from conftest import ROOT, cell_status, sim_ur_dict, wait_until  # noqa: E402
from kinematics import load_robot  # noqa: E402
from sim_drivers.ur_emulator.testing import EmulatorProcess  # noqa: E402

CELL = [sys.executable, "-m", "cell.cli"]
PICKS = 20


# ~45-70 s on 2 cores: slow (the default suite's budget); the daemon through ur_rtde stays in the default run in
# tests/cell/test_ur_stops.py and test_ur_network_drop.py, this loop's protective stop in the sim's tests/cell/test_loop.py
@pytest.mark.slow
def test_the_cell_recovers_a_protective_stop_over_20_picks_through_ur_rtde(tmp_path):
    data = tmp_path / "data"
    d = sim_ur_dict(data, protective_stop_holdoff_s=1.0)
    cfg = tmp_path / "sim_ur.yaml"
    cfg.write_text(yaml.safe_dump(d))
    # Three times real time: the loop's moves and descents take a third of the wall clock.
    with EmulatorProcess(cfg, world="bins", time_scale=3.0, log=tmp_path / "emulator.log") as em:
        run = subprocess.Popen(CELL + ["run", "--config", str(cfg), "--data", str(data), "--max-picks", str(PICKS)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        try:
            wait_until(lambda: (cell_status(data) or {}).get("picks", 0) >= 3, 120, "three picks")
            em.admin("protective_stop", reason="test: a person walked into the cell")
            paused = wait_until(lambda: (s := cell_status(data)) and s["state"] == "paused" and s, 60, "the pause")
            assert "protective stop" in paused["reason"]
            picks_at_stop = paused["picks"]
            assert em.admin("status")["safety_mode"] == 3
            subprocess.run(CELL + ["resume", "--data", str(data)], check=True, capture_output=True, timeout=30,
                           cwd=ROOT)
            wait_until(lambda: (s := cell_status(data)) and s["state"] == "running" and s["picks"] > picks_at_stop, 60,
                     "picks after the resume")
            assert em.admin("status")["safety_mode"] == 1

            def finished():
                s = cell_status(data)
                assert s is None or s["state"] != "paused", f"the cell paused: {s['reason']}"
                return run.poll() is not None
            wait_until(finished, 240, f"{PICKS} picks")
            out, _ = run.communicate(timeout=60)
        finally:
            if run.poll() is None:
                run.kill()
                run.communicate()
        assert run.returncode == 0, out[-3000:]
        world = em.admin("world")
    events = [json.loads(line) for line in (data / "logs" / "cell.jsonl").read_text().splitlines()]
    assert any(e["event"] == "recover" for e in events)
    # the controller's log names each protective stop's cause, as a real controller's log does
    assert "PROTECTIVE STOP: test: a person walked into the cell" in (tmp_path / "emulator.log").read_text()
    db = sqlite3.connect(data / "store.sqlite")
    rows = db.execute("SELECT q, z, contact, reason, y, g_u, g_v, width, height FROM records").fetchall()
    assert len(rows) >= PICKS
    robot = load_robot(d["robot"]["model"], tool_offset=d["robot"]["tool_offset"])
    for q, z, contact, reason, y, gu, gv, w, h in rows:
        p = robot.tooltip_position(np.array(json.loads(q)))
        assert z == pytest.approx(p[2], abs=1e-9)  # the label is FK of the joint angles ur_rtde reported
        np.testing.assert_allclose(json.loads(contact), p, atol=1e-9)
        # y is read after the seal wait at the contact pose: a seal stop is always y = 1, and with the emulator's
        # 150 ms vacuum rise most seals show only after the force has stopped the descent.
        assert reason in ("vacuum_seal", "force", "travel_limit", "timeout") and (reason != "vacuum_seal" or y == 1)
        assert 0 <= gu < w and 0 <= gv < h
        assert d["bins"]["pick"]["pose"]["xyz"][2] - 0.01 < z < 0.32
    assert any(y for *_, y, _gu, _gv, _w, _h in rows)
    carried = sum(len(v) for v in world["bins"].values())
    assert carried > 0 and not world["escaped"]  # the emulated world still holds its items
