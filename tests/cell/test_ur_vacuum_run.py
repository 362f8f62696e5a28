"""`cell run` on config/sim_ur.yaml against the UR emulator's bin world with the vacuum switch stuck high
injected mid-run: the daemon pauses with a clear `vacuum:` reason instead of labelling pokes, and once the
switch works again `cell resume` carries on. Uses the emulator's fixed ports: not to be run in parallel
with another emulator test."""

import json
import subprocess
import sys
import time

import pytest
import yaml

pytest.importorskip("rtde_control")
pytest.importorskip("mujoco")

from conftest import ROOT, cell_status, sim_ur_dict, wait_until  # noqa: E402
from sim_drivers.ur_emulator.testing import EmulatorProcess  # noqa: E402
from store import Store  # noqa: E402

CELL = [sys.executable, "-m", "cell.cli"]
PICKS = 8


# Slow (~35 s of emulated cell): the default run makes the same claim in its parts, cheaper: through ur_rtde
# and the emulator, a stuck switch faults the loop's poke before the descent with the valve closed
# (test_ur_vacuum.py::test_a_stuck_switch_pauses_the_loop_before_the_descent); the daemon pauses on it with a
# `vacuum:` reason, labels nothing while stuck and picks again once resumed
# (test_vacuum_timing.py::test_the_daemon_pauses_on_a_stuck_vacuum_switch); and `cell run` / `cell resume`
# through ur_rtde recover a pause (test_ur_loop.py).
@pytest.mark.slow
def test_a_stuck_vacuum_switch_pauses_the_cell_until_resumed(tmp_path):
    data = tmp_path / "data"
    cfg = tmp_path / "sim_ur.yaml"
    cfg.write_text(yaml.safe_dump(sim_ur_dict(data, protective_stop_holdoff_s=1.0)))
    with EmulatorProcess(cfg, world="bins", time_scale=3.0, log=tmp_path / "emulator.log") as em:
        run = subprocess.Popen(CELL + ["run", "--config", str(cfg), "--data", str(data), "--max-picks", str(PICKS)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        try:
            wait_until(lambda: (cell_status(data) or {}).get("picks", 0) >= 2, 120, "two picks")
            em.admin("vacuum_switch", stuck="high")
            paused = wait_until(lambda: (s := cell_status(data)) and s["state"] == "paused" and s, 60, "the pause")
            assert paused["reason"].startswith("vacuum: ") and "vacuum switch stuck high" in paused["reason"], paused
            n = paused["picks"]
            time.sleep(1.0)
            assert cell_status(data)["picks"] == n  # nothing labelled while the switch is stuck
            st = em.admin("status")
            assert st["valve"] is False and st["safety_mode"] == 1  # valve closed again, no stop needed
            em.admin("vacuum_switch", stuck=None)
            subprocess.run(CELL + ["resume", "--data", str(data)], check=True, capture_output=True, timeout=30,
                           cwd=ROOT)
            wait_until(lambda: (s := cell_status(data)) and s["state"] == "running" and s["picks"] > n, 60,
                     "picks after the resume")
            out, _ = run.communicate(timeout=240)
        finally:
            if run.poll() is None:
                run.kill()
                run.communicate()
        assert run.returncode == 0, out[-3000:]
    events = [json.loads(line) for line in (data / "logs" / "cell.jsonl").read_text().splitlines()]
    assert any(e["event"] == "state" and (e.get("reason") or "").startswith("vacuum: ") for e in events)
    with Store.open(data, readonly=True) as s:
        assert len(s) >= PICKS and s.verify() == []
