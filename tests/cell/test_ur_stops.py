"""Stops the host did not make, and networks that drop: `cell run` through unmodified ur_rtde against the UR
controller emulator (issue 25, points 1 and 2).

- A person's Stop or Pause on the teach pendant mid-descent is theirs: the cell pauses with "program stopped
  on the controller" and the arm stays where it stopped (no rise, no move home) until `cell resume`.
- Networks that drop: tests/test_ur_network_drop.py, on these helpers.

ur_rtde fixes the ports: these tests must not run in parallel with other emulator tests."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("rtde_control")
pytest.importorskip("mujoco")

from conftest import ROOT, cell_status, sim_ur_dict, wait_until  # noqa: E402
from sim_drivers.ur_emulator.testing import EmulatorProcess  # noqa: E402

CELL = [sys.executable, "-m", "cell.cli"]


class Cell:
    """`cell run` on the emulator, and what the tests ask of it."""

    def __init__(self, tmp_path: Path, em: EmulatorProcess, cfg: Path, data: Path):
        self.em, self.data, self.log = em, data, data / "logs" / "cell.jsonl"
        self.out = tmp_path / "cell.out"
        with open(self.out, "w") as out:
            self.proc = subprocess.Popen(CELL + ["run", "--config", str(cfg), "--data", str(data)], stdout=out,
                                         stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        self.seen = 0  # log lines read so far

    def events(self) -> list[dict]:
        lines = self.log.read_text().splitlines() if self.log.exists() else []
        return [json.loads(line) for line in lines if line.strip()]

    def picks(self) -> int:
        return (cell_status(self.data) or {}).get("picks", 0)

    def wait_for_motion(self, descent: bool, timeout: float = 120.0) -> dict:
        """Emulator status the moment a descent (the fast RTDE watchdog is set) or a transit (a move under
        the idle watchdog, high above the bins) is under way."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.output()
            st = self.em.admin("status")
            fast = (st["watchdog_hz"] or 0) >= 5.0
            if st["motion"] in ("movel", "movej") and fast == descent and (descent or st["tcp"][2] > 0.2):
                return st
            time.sleep(0.02)  # not faster: the emulator's status takes its lock, which its RTDE threads need
        raise AssertionError(f"no {'descent' if descent else 'transit'} in {timeout} s")

    def pause_after(self, t_event: float, timeout: float = 30.0) -> dict:
        """The first `state: paused` event logged after wall time t_event."""
        def paused():
            return next((e for e in self.events() if e["event"] == "state" and e["state"] == "paused"
                         and e["t"] >= t_event - 0.01), None)
        try:
            return wait_until(paused, timeout, "the pause")
        except AssertionError:
            raise AssertionError(f"no pause in {timeout} s; the cell's last events: {self.events()[-5:]}; its output: "
                                 f"{self.output()}") from None

    def resume(self) -> None:
        out = subprocess.run(CELL + ["resume", "--data", str(self.data)], capture_output=True, text=True, timeout=90,
                             cwd=ROOT)
        assert out.returncode == 0, out.stdout + out.stderr

    def running_again(self, timeout: float = 120.0) -> None:
        n = self.picks()
        wait_until(lambda: (s := cell_status(self.data)) and s["state"] == "running" and s["picks"] > n, timeout,
                   "a pick after the resume")

    def output(self) -> str:
        return self.out.read_text()[-3000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            subprocess.run(CELL + ["stop", "--data", str(self.data)], capture_output=True, timeout=60, cwd=ROOT)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _start(tmp_path):
    data = tmp_path / "data"
    cfg = tmp_path / "sim_ur.yaml"
    cfg.write_text(yaml.safe_dump(sim_ur_dict(data, protective_stop_holdoff_s=1.0)))
    em = EmulatorProcess(cfg, world="bins", time_scale=2.0, log=tmp_path / "emulator.log",
                         extra=["--log-level", "info"]).start()
    c = Cell(tmp_path, em, cfg, data)
    try:
        wait_until(lambda: (cell_status(data) or {}).get("picks", 0) >= 1, 180, "the first pick")
    except BaseException:
        c.stop()
        em.stop()
        raise
    return c


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """One cell for the pendant tests (each leaves it running again): a start costs ~30 s on 2 cores."""
    c = _start(tmp_path_factory.mktemp("cell"))
    try:
        yield c
    finally:
        c.stop()
        c.em.stop()
    assert c.proc.returncode == 0, c.output()


def still(em, seconds: float) -> tuple[np.ndarray, dict]:
    """The arm's joints now and `seconds` later (they must not have moved), and the last status."""
    q0 = np.asarray(em.admin("status")["q"])
    time.sleep(seconds)
    st = em.admin("status")
    np.testing.assert_allclose(st["q"], q0, atol=1e-6, err_msg="the arm moved while the cell was paused")
    return q0, st


@pytest.mark.parametrize("button", ["stop", pytest.param("pause", marks=pytest.mark.slow)])  # pause: slow (suite budget)
def test_a_pendant_stop_or_pause_mid_descent_pauses_the_cell_where_the_arm_is(cell, button):
    em = cell.em
    cell.wait_for_motion(descent=True)
    t = time.time()
    assert em.admin("pendant", button=button)["result"] == f"program {'stopped' if button == 'stop' else 'paused'}"
    e = cell.pause_after(t)
    assert e["reason"].startswith("program stopped on the controller") and "\n" not in e["reason"], e["reason"]
    braked = em.admin("status")
    time.sleep(0.5)  # the arm brakes to a standstill (at most ~0.1 s at the descent's speed)
    q, st = still(em, 3.0)  # no rise, no move home, no restarted program
    assert st["tcp"][2] < braked["tcp"][2] + 1e-4
    # Nothing restarted the program: a Stop ended it; a paused one waits for Play, or the descent's RTDE
    # watchdog (which the host no longer kicks) has ended it
    assert not st["program"] or (button == "pause" and st["paused"]), st["messages"]
    assert sum("started" in m for m in st["messages"]) == sum("started" in m for m in braked["messages"])
    assert not any(e["event"] == "recover" and e["t"] >= t for e in cell.events())
    cell.resume()  # a person decides: the program starts again, the cell carries on
    cell.running_again()
    assert any(e["event"] == "recover" and e["t"] >= t for e in cell.events())
