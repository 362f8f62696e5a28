"""The collection daemon end to end: control socket, faults, kill -9, retraining hook (instant drivers)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from cell.config import load_config
from cell.control import request
from cell.daemon import Daemon
from cell.hardware import build_hardware
from conftest import ROOT, daemon_status, instant_dict, start_daemon, wait_for, write_config
from store import Store


@pytest.fixture
def in_process(tmp_path):
    """A daemon on instant drivers in a thread, so tests can look at the hardware it leaves behind."""
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    hw = build_hardware(cfg)
    d = Daemon(cfg, hardware=hw, status_stream=open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    wait_for(lambda: daemon_status(d.data_dir)["picks"] >= 3, what="first picks")
    yield d, hw, t
    if t.is_alive():
        request(d.data_dir, "stop")
        t.join(10)


def test_pause_resume_stop_over_the_socket(in_process):
    d, hw, t = in_process
    assert request(d.data_dir, "pause")["accepted"] == "pause"
    wait_for(lambda: daemon_status(d.data_dir)["state"] == "paused", what="paused")
    n = daemon_status(d.data_dir)["picks"]
    time.sleep(0.3)
    assert daemon_status(d.data_dir)["picks"] == n
    request(d.data_dir, "resume")
    wait_for(lambda: daemon_status(d.data_dir)["picks"] > n + 2, what="picks after resume")
    s = daemon_status(d.data_dir)
    for key in ("state", "picks", "success_rate", "picks_per_hour", "pick_bin", "place_bin", "episode", "retrain"):
        assert key in s
    request(d.data_dir, "stop")
    t.join(10)
    assert not t.is_alive()
    # Parked at the camera-clear pose (out of the camera's view, above the bins' rims) with the vacuum off and
    # nothing held.
    np.testing.assert_allclose(hw.arm.joint_positions(), d.cfg.arm.camera_clear.q)
    assert hw.arm.pose[2, 3] > d.loop.limits.travel_z
    assert not hw.gripper.on and hw.arm.held is None
    assert not (d.data_dir / "control.sock").exists()
    with Store.open(d.data_dir, readonly=True) as s:
        assert s.verify() == [] and len(s) >= n + 2


def test_protective_stop_pauses_until_resume_recovers(in_process):
    d, hw, t = in_process
    hw.arm.inject_protective_stop()
    wait_for(lambda: daemon_status(d.data_dir)["state"] == "paused", what="pause on protective stop")
    s = daemon_status(d.data_dir)
    assert "protective stop" in s["reason"] and hw.arm.stopped
    request(d.data_dir, "resume")
    wait_for(lambda: daemon_status(d.data_dir)["state"] == "running", what="running again")
    assert not hw.arm.stopped


def test_camera_timeout_pauses_with_a_clear_status(in_process):
    d, hw, t = in_process
    hw.camera.inject_timeouts(100)
    wait_for(lambda: daemon_status(d.data_dir)["state"] == "paused", what="pause on camera fault")
    assert "camera" in daemon_status(d.data_dir)["reason"]
    hw.camera.timeouts = 0
    request(d.data_dir, "resume")
    n = daemon_status(d.data_dir)["picks"]
    wait_for(lambda: daemon_status(d.data_dir)["picks"] > n, what="picks after camera recovered")


def test_reset_bins_starts_a_new_episode(in_process):
    d, hw, t = in_process
    ep = daemon_status(d.data_dir)["episode"]
    request(d.data_dir, "reset-bins")
    wait_for(lambda: daemon_status(d.data_dir)["state"] == "awaiting_reset", what="awaiting reset")
    # parked at the camera-clear pose, out of the operator's way at the bins
    np.testing.assert_allclose(hw.arm.joint_positions(), d.cfg.arm.camera_clear.q)
    assert not hw.gripper.on
    request(d.data_dir, "confirm-reset")
    wait_for(lambda: daemon_status(d.data_dir)["state"] == "running", what="running after reset")
    assert daemon_status(d.data_dir)["episode"] == ep + 1 and daemon_status(d.data_dir)["pick_bin"] == "A"


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to act as another user")
def test_another_user_cannot_open_the_socket(in_process):
    d, hw, t = in_process
    sock = d.data_dir / "control.sock"
    assert (sock.stat().st_mode & 0o777) == 0o600
    probe = textwrap.dedent(f"""
        import os, socket
        os.setgid(65534); os.setuid(65534)
        s = socket.socket(socket.AF_UNIX)
        try:
            s.connect({str(sock)!r}); print("connected")
        except PermissionError:
            print("denied")
    """)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=20)
    assert out.stdout.strip() == "denied", out.stderr


@pytest.mark.slow  # ~9 s; tests/cell/test_daemon_sim.py's kill -9 and tests/store's kill -9 mid-write are in the default run
def test_kill_9_at_random_moments_then_resume(tmp_path):
    cfg = write_config(tmp_path, instant_dict(tmp_path / "data"))
    data = tmp_path / "data"
    rng = np.random.default_rng(7)
    counts = []
    for _i in range(6):
        p = start_daemon(cfg, data)
        wait_for(lambda: daemon_status(data)["picks"] >= 1, what="daemon picking")
        time.sleep(rng.uniform(0.0, 0.4))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        res = subprocess.run([sys.executable, "-m", "cell.cli", "data", "verify", str(data)],
                             capture_output=True, text=True, cwd=ROOT)
        assert res.returncode == 0, res.stdout + res.stderr
        with Store.open(data, readonly=True) as s:
            counts.append(len(s))
    assert counts == sorted(counts) and counts[-1] > counts[0]
    p = start_daemon(cfg, data, "--max-picks", "5")  # a stale socket from the killed daemon does not block a restart
    assert p.wait(30) == 0, p.stderr.read().decode()
    with Store.open(data, readonly=True) as s:
        assert len(s) == counts[-1] + 5 and s.verify() == []
        # A restarted simulated cell re-drops its items: each start is a new episode, numbered on.
        episodes = [r.episode for r in s.records()]
        assert episodes == sorted(episodes) and len(set(episodes)) >= 7


def test_sigterm_stops_gracefully(tmp_path):
    cfg = write_config(tmp_path, instant_dict(tmp_path / "data"))
    p = start_daemon(cfg, tmp_path / "data")
    wait_for(lambda: daemon_status(tmp_path / "data")["picks"] >= 2, what="picks")
    p.send_signal(signal.SIGTERM)
    assert p.wait(20) == 0
    events = [json.loads(l)["event"] for l in (tmp_path / "data" / "logs" / "cell.jsonl").read_text().splitlines()]
    assert events[-2:] == ["stopping", "stopped"]


def test_unsafe_config_refuses_to_start(tmp_path):
    d = instant_dict(tmp_path / "data")
    d["descent"]["speed"] = 0.5
    p = start_daemon(write_config(tmp_path, d), tmp_path / "data")
    assert p.wait(30) == 2
    err = p.stderr.read().decode()
    assert "unsafe configuration" in err and "descent.speed" in err and "Traceback" not in err


TRAINER = textwrap.dedent("""
    import json, os, sys, pathlib, sqlite3
    data = pathlib.Path(sys.argv[1])
    (data / "trainer-env.json").write_text(json.dumps(
        {"nice": os.getpriority(os.PRIO_PROCESS, 0), "omp": os.environ.get("OMP_NUM_THREADS")}))
    n = sqlite3.connect(data / "store.sqlite").execute("select count(*) from records").fetchone()[0]
    (data / "registry" / f"v{n}").mkdir(parents=True, exist_ok=True)  # a pointer names a model inside the registry
    (data / "registry" / f"v{n}" / "model.pt").write_bytes(b"")
    (data / "registry" / "current.json").write_text(json.dumps(
        {"version": f"v{n}", "model": f"v{n}/model.pt", "metrics": {"test_rmse_mm": 12.5, "sensor_rmse_mm": 40.0, "test_n": 3, "train_n": n}}))
""")


def test_the_retrain_hook_reports_from_its_own_process(tmp_path):
    (tmp_path / "trainer.py").write_text(TRAINER)
    d = instant_dict(tmp_path / "data")
    d["retrain"].update(enabled=True, every=10, command=["{python}", str(tmp_path / "trainer.py"), "{data}"],
                        nice=7, threads=3)
    cfg = write_config(tmp_path, d)
    p = start_daemon(cfg, tmp_path / "data")
    try:
        s = wait_for(lambda: (lambda s: s if s["retrain"]["model_version"] else None)(daemon_status(tmp_path / "data")),
                     what="a retrained model")
        # The trainer yields the CPU to the pick loop: lower priority, the configured thread count.
        env = json.loads((tmp_path / "data" / "trainer-env.json").read_text())
        assert env == {"nice": os.getpriority(os.PRIO_PROCESS, 0) + 7, "omp": "3"}
        assert s["retrain"]["model_metrics"]["test_rmse_mm"] == 12.5
        assert s["retrain"]["last"]["status"] == "ok" and s["retrain"]["last"]["last_id"] >= 10
        out = subprocess.run([sys.executable, "-m", "cell.cli", "status", "--data", str(tmp_path / "data")],
                             capture_output=True, text=True, cwd=ROOT)
        assert "test RMSE 12.5 mm (raw sensor 40.0 mm" in out.stdout
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(20)


def test_status_without_a_daemon_is_a_clear_error(tmp_path):
    out = subprocess.run([sys.executable, "-m", "cell.cli", "status", "--data", str(tmp_path)],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 3 and "no cell is running" in out.stderr


def test_both_bins_empty_waits_for_a_person_instead_of_swapping_for_ever(in_process):
    """Every bin looks empty (a detector that always says so): after MAX_SWAPS_IN_A_ROW swaps without a poke the
    cell parks and awaits a bin reset, with a reason naming the detector; confirming the reset pokes again."""
    from cell.daemon import MAX_SWAPS_IN_A_ROW
    d, hw, t = in_process
    swaps = daemon_status(d.data_dir)["swaps"]
    real = d.loop.check_empty
    d.loop.check_empty = lambda frame: True
    s = wait_for(lambda: (st := daemon_status(d.data_dir))["state"] == "awaiting_reset" and st, what="awaiting reset")
    assert "both bins look empty" in s["reason"] and "empty_bin.source" in s["reason"]
    assert s["swaps"] - swaps == MAX_SWAPS_IN_A_ROW  # then it stopped swapping
    d.loop.check_empty = real
    n = s["picks"]
    request(d.data_dir, "confirm-reset")
    wait_for(lambda: daemon_status(d.data_dir)["picks"] > n, what="picks after the reset")


def test_daemon_hands_its_robot_model_to_the_drivers(tmp_path):
    """One robot model a process: the model the daemon checks the config and runs the loop with is the one
    its drivers (here the instant arm's IK) use."""
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    d = Daemon(cfg, status_stream=open(os.devnull, "w"))
    try:
        assert d.hw.arm.robot is d.loop.robot
    finally:
        d.hw.close()
        d.store.close()
