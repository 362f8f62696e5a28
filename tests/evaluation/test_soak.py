"""The kill -9 soak (bench/soak_kill.py), shortened: slow, run with `python3 -m pytest -m slow`."""

import subprocess
import sys

import pytest

from conftest import ROOT


@pytest.mark.slow
def test_kill_soak_loses_nothing():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "soak_kill.py"), "--kills", "12", "--seed", "3"],
                         capture_output=True, text=True, cwd=ROOT, timeout=900)
    counts = dict(line.split(": ") for line in out.stdout.splitlines() if ": " in line)
    assert int(counts["kills"]) == 12 and int(counts["kills_during_retrain"]) >= 1
    for key in ("records_lost", "stale_trainers", "verify_failures", "start_failures"):
        assert counts[key] == "0", out.stdout + out.stderr
    assert out.returncode == 0


@pytest.mark.slow
def test_recover_kill_soak_hides_nothing():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "soak_kill.py"), "--kills", "0", "--recover-kills", "5",
                          "--seed", "4"], capture_output=True, text=True, cwd=ROOT, timeout=900)
    counts = dict(line.split(": ") for line in out.stdout.splitlines() if ": " in line)
    assert int(counts["recover_kills"]) == 5 and int(counts["records"]) >= 50, out.stdout + out.stderr
    for key in ("records_lost", "recover_disagreements", "recover_hidden", "recover_failures"):
        assert counts[key] == "0", out.stdout + out.stderr
    assert out.returncode == 0


@pytest.mark.slow
def test_kills_while_a_reset_awaits_never_poke_before_the_confirm():
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "soak_kill.py"), "--kills", "0", "--reset-kills", "3",
                          "--seed", "3"], capture_output=True, text=True, cwd=ROOT, timeout=900)
    counts = dict(line.split(": ") for line in out.stdout.splitlines() if ": " in line)
    assert int(counts["reset_kills"]) == 3, out.stdout + out.stderr
    for key in ("records_lost", "verify_failures", "start_failures", "resets_forgotten", "pokes_before_confirm",
                "no_picks_after_confirm"):
        assert counts[key] == "0", out.stdout + out.stderr
    assert out.returncode == 0
