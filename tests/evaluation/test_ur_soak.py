"""Issue 12's long run, as a slow test: `cell run` on config/sim_ur.yaml (the real driver against the strict
UR emulator's bin world) for 200 pokes, with a protective stop, a watchdog stop of a frozen daemon and a
stuck vacuum switch injected. Every record verifies (bench/ur_soak.py does the work; ~7 min on 2 cores)."""

import json
import subprocess
import sys

import pytest

from conftest import ROOT

pytest.importorskip("rtde_control")


@pytest.mark.slow
def test_200_pokes_through_ur_rtde_with_faults_injected_all_verify(tmp_path):
    out = tmp_path / "soak.json"
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "ur_soak.py"), "--pokes", "200", "--json", str(out)],
                         capture_output=True, text=True, timeout=2400, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["records"] >= 200 and r["verify_problems"] == 0 and r["exit_status"] == 0
    faults = {f["fault"]: f for f in r["faults"]}
    assert faults["protective stop"]["paused"].startswith("protective stop")
    assert faults["watchdog kill"]["program_stopped"] and faults["watchdog kill"]["safety_mode"] == 1
    assert faults["watchdog kill"]["max_force_n"] <= faults["watchdog kill"]["max_force_allowed_n"]
    assert faults["vacuum switch stuck high"]["paused"].startswith("vacuum: ")
