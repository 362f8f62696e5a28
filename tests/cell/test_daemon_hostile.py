"""The daemon under an unlucky or hostile operator (issue 22): a stop on a full disk, a restart mid-reset, a
command that timed out, bad --max-picks, strays and long paths at the control socket, SIGINT at any instant."""

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from cell.config import load_config
from cell.control import ControlError, request
from cell.daemon import Daemon
from conftest import (
    cli,
    daemon_status,
    daemon_with_a_disk_that_fills,
    instant_dict,
    mount_tmpfs,
    sim_dict,
    start_daemon,
    wait_for,
    write_config,
)
from store import Store


def events(data: Path) -> list[dict]:
    log = data / "logs" / "cell.jsonl"
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def one_error_line(stderr: str) -> str:
    """The single `cell: ...` line of a command's stderr (a daemon's status lines aside), no traceback."""
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("cell:")]
    assert len(lines) == 1, stderr
    return lines[0]


def stop_and_wait(p, data):
    try:
        request(data, "stop")
    except ControlError:
        pass
    try:
        p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# --------------------------------------------------------------------------- point 7: --max-picks
@pytest.mark.parametrize("n", ["0", "-5"])
def test_max_picks_below_one_is_refused_before_any_poke(tmp_path, n):
    cfg = write_config(tmp_path, instant_dict(tmp_path / "data"))
    out = cli("run", "--config", cfg, "--data", tmp_path / "data", "--max-picks", n)
    assert out.returncode == 2, out.stderr
    assert "--max-picks" in one_error_line(out.stderr) and n in out.stderr
    assert not (tmp_path / "data").exists()  # refused before the store was opened: no poke, nothing written


# ------------------------------------------------------------------- point 2: stop on a full disk
def test_stop_on_a_full_disk_is_refused_while_records_wait_in_memory(tmp_path, monkeypatch):
    """`cell stop` while the full disk holds records in memory is refused (exit 1, one line saying why);
    the cell keeps waiting for room, writes them, resumes, and a stop then loses nothing."""
    d, full = daemon_with_a_disk_that_fills(tmp_path, monkeypatch)
    outcome = {}

    def run():
        try:
            outcome["rc"] = d.run()
        except BaseException as exc:  # what the test reports
            outcome["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        wait_for(lambda: daemon_status(d.data_dir)["picks"] >= 3, what="picks")
        full.set()
        wait_for(lambda: (s := daemon_status(d.data_dir))["state"] == "paused" and s["queued"] >= 1, what="paused, records held")
        out = cli("stop", "--data", d.data_dir)
        assert out.returncode == 1 and out.stdout == ""
        line = one_error_line(out.stderr)
        assert "disk" in line and "full" in line and "records" in line and "free space" in line, line
        time.sleep(0.3)  # nothing was queued behind the refusal
        assert t.is_alive() and daemon_status(d.data_dir)["state"] == "paused"
        full.clear()
        wait_for(lambda: daemon_status(d.data_dir)["state"] == "running", what="resumed by itself")
        out = cli("stop", "--data", d.data_dir)
        assert out.returncode == 0, out.stderr
        t.join(30)
    finally:
        full.clear()
        if t.is_alive():
            request(d.data_dir, "stop")
            t.join(30)
    assert outcome == {"rc": 0}
    with Store.open(d.data_dir, readonly=True) as s:
        assert len(s) == d.session_picks and s.verify() == []


@pytest.fixture
def tmpfs(tmp_path):
    yield from mount_tmpfs(tmp_path, "8m")


def fill(path: Path) -> None:
    """Fills the disk `path` is on; one the daemon's records already filled cannot take even the file."""
    try:
        with open(path, "wb") as f:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
    except OSError:
        pass


def test_sigterm_on_a_real_full_disk_waits_for_room_to_store_every_pick(tmp_path, tmpfs):
    """A real disk fills; SIGTERM then makes the daemon wait (saying why, once) until there is room, write
    what it holds, and exit 0 with every pick stored."""
    data = tmpfs / "data"
    cfg = write_config(tmp_path, instant_dict(data))
    p = start_daemon(cfg, data)
    try:
        wait_for(lambda: daemon_status(data)["picks"] >= 2, what="picks")
        fill(tmpfs / "filler")
        wait_for(lambda: (s := daemon_status(data))["state"] == "paused" and s["queued"] >= 1, timeout=60,
                 what="paused with records held")
        p.send_signal(signal.SIGTERM)
        wait_for(lambda: any(e["event"] == "stop_waits_for_room" for e in events(data)), what="the wait said")
        time.sleep(0.5)
        assert p.poll() is None  # holding them
        held = daemon_status(data)
        (tmpfs / "filler").unlink()
        assert p.wait(60) == 0, p.stderr.read().decode()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    with Store.open(data, readonly=True) as s:
        assert len(s) == held["records"] + held["queued"] and s.verify() == []
    assert "disk" in p.stderr.read().decode()


# ------------------------------------------------------------------- point 5: restart mid-reset
def test_a_daemon_killed_while_awaiting_a_reset_awaits_it_again(tmp_path):
    cfg = write_config(tmp_path, instant_dict(tmp_path / "data"))
    data = tmp_path / "data"
    p = start_daemon(cfg, data)
    try:
        wait_for(lambda: daemon_status(data)["picks"] >= 2, what="picks")
        request(data, "reset-bins")
        wait_for(lambda: daemon_status(data)["state"] == "awaiting_reset", what="awaiting reset")
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        with Store.open(data, readonly=True) as s:
            n = len(s)
        p = start_daemon(cfg, data)
        s = wait_for(lambda: (s := daemon_status(data))["state"] != "starting" and s, what="started")
        assert s["state"] == "awaiting_reset" and "bin reset" in s["reason"], s
        for _ in range(10):  # it stays parked: no poke before the operator confirms
            time.sleep(0.05)
            assert daemon_status(data)["state"] == "awaiting_reset" and daemon_status(data)["picks"] == 0
        with Store.open(data, readonly=True) as st:
            assert len(st) == n
        log = events(data)
        restarted = max(i for i, e in enumerate(log) if e["event"] == "start")
        assert not [e for e in log[restarted:] if e["event"] in ("pick", "home")]  # not even a move home
        ep = daemon_status(data)["episode"]
        request(data, "confirm-reset")
        wait_for(lambda: daemon_status(data)["picks"] >= 1, what="picking after the confirm")
        assert daemon_status(data)["episode"] >= ep + 1
    finally:
        stop_and_wait(p, data)
    # Confirmed: the next start pokes at once.
    p = start_daemon(cfg, data, "--max-picks", "2")
    assert p.wait(60) == 0, p.stderr.read().decode()


def test_an_unreadable_record_of_a_pending_reset_is_taken_as_pending(tmp_path):
    """In doubt, a person confirms before the arm moves."""
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    with Store.open(tmp_path / "data", cell_id=cfg.cell.id) as s:
        s.set_meta("awaiting_reset", [1, 2])
    d = Daemon(cfg, status_stream=open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        s = wait_for(lambda: (s := daemon_status(d.data_dir))["state"] != "starting" and s, what="started")
        assert s["state"] == "awaiting_reset" and "unreadable" in s["reason"] and s["picks"] == 0
    finally:
        request(d.data_dir, "stop")
        t.join(20)


# ------------------------------------------------------------- point 6: a command that timed out
def stopped(pid: int) -> bool:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "T"


@pytest.mark.parametrize("cmd", ["pause", "stop"])
def test_a_command_that_timed_out_is_withdrawn(tmp_path, cmd):
    """A frozen daemon (SIGSTOP) gets a command; the client gives up, saying it was not carried out; the
    daemon, thawed, reads it past its deadline and drops it (its log says so): the cell goes on running."""
    cfg = write_config(tmp_path, instant_dict(tmp_path / "data"))
    data = tmp_path / "data"
    p = start_daemon(cfg, data)
    try:
        wait_for(lambda: daemon_status(data)["picks"] >= 2, what="picks")
        os.kill(p.pid, signal.SIGSTOP)
        wait_for(lambda: stopped(p.pid), what="frozen")
        with pytest.raises(ControlError, match="did not answer within 1 s.*not carried out"):
            request(data, cmd, timeout=1.0)
        os.kill(p.pid, signal.SIGCONT)
        e = wait_for(lambda: [e for e in events(data) if e["event"] == "request_withdrawn"], what="withdrawn")
        assert e[0]["cmd"] == cmd and e[0]["late_s"] > 0
        n = daemon_status(data)["picks"]
        wait_for(lambda: daemon_status(data)["picks"] > n + 2, what="still picking")
        assert daemon_status(data)["state"] == "running" and p.poll() is None
        assert not [e for e in events(data) if e["event"] == "command" and e["cmd"] == cmd]
    finally:
        os.kill(p.pid, signal.SIGCONT)
        stop_and_wait(p, data)


# ---------------------------------------------------- points 11 and 14: what lies at the socket's path
@pytest.mark.parametrize("kind", ["file", "directory", "symlink"])
def test_something_not_a_socket_at_control_sock_is_named_but_kept(tmp_path, kind):
    cfg = write_config(tmp_path, instant_dict(tmp_path / "data"))
    data = tmp_path / "data"
    assert start_daemon(cfg, data, "--max-picks", "1").wait(60) == 0
    sock = data / "control.sock"
    if kind == "file":
        sock.write_text("the operator's notes\n")
    elif kind == "directory":
        sock.mkdir()
        (sock / "inside").write_text("kept")
    else:
        (tmp_path / "target").write_text("kept")
        sock.symlink_to(tmp_path / "target")
    p = start_daemon(cfg, data, "--max-picks", "1")
    assert p.wait(60) == 1
    line = one_error_line(p.stderr.read().decode())
    assert str(sock) in line and "not" in line and "socket" in line, line
    if kind == "file":
        assert sock.read_text() == "the operator's notes\n"
    elif kind == "directory":
        assert (sock / "inside").read_text() == "kept"
    else:
        assert sock.is_symlink() and (tmp_path / "target").read_text() == "kept"


def padded_dir(tmp_path: Path, length: int) -> Path:
    """A directory path of exactly `length` bytes under tmp_path."""
    pad = length - len(str(tmp_path)) - 1
    assert 0 < pad < 250
    return tmp_path / ("d" * pad)


def test_a_data_dir_too_long_for_the_socket_is_refused_in_one_line(tmp_path):
    from cell.control import MAX_DATA_DIR
    # 92 bytes: control.sock's own path (105) is under the kernel's 107, the temporary name is not.
    for length in (92, MAX_DATA_DIR + 1):
        data = padded_dir(tmp_path, length)
        cfg = write_config(tmp_path, instant_dict(data))
        out = cli("check-config", cfg)
        assert out.returncode == 2, out.stdout
        one_error_line(out.stderr)  # its problems listed below it (one line each), as for any config
        assert f"cell.data_dir: {data} is {length} bytes" in out.stderr and str(MAX_DATA_DIR) in out.stderr
        out = cli("run", "--config", cfg, "--max-picks", "1")
        assert out.returncode == 2
        line = one_error_line(out.stderr)
        assert "cell.data_dir" in line and str(MAX_DATA_DIR) in line, line
        assert not data.exists()
    data = padded_dir(tmp_path, MAX_DATA_DIR)  # the longest that fits runs
    cfg = write_config(tmp_path, instant_dict(data))
    assert cli("check-config", cfg).returncode == 0
    out = cli("run", "--config", cfg, "--max-picks", "1")
    assert out.returncode == 0, out.stderr
    out = cli("run", "--config", cfg, "--data", padded_dir(tmp_path, MAX_DATA_DIR + 5), "--max-picks", "1")
    assert out.returncode == 2 and "--data" in one_error_line(out.stderr)


# ------------------------------------------------------------------- point 16: SIGINT at any instant
def sigint_at(tmp_path: Path, name: str, ready) -> subprocess.CompletedProcess:
    """`cell run` on the sim config, SIGINT once `ready(pid, data)` holds (polled), and what it did."""
    d = sim_dict()
    data = tmp_path / name
    d["cell"]["data_dir"] = str(data)
    d["retrain"]["enabled"] = False
    cfg = write_config(tmp_path, d, f"{name}.yaml")
    p = start_daemon(cfg, data)
    try:
        end = time.monotonic() + 120
        while not ready(p.pid, data):
            assert p.poll() is None, p.stderr.read().decode()
            assert time.monotonic() < end, f"never reached {name}"
            time.sleep(0.002)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return subprocess.CompletedProcess(p.args, p.returncode, out.decode(), err.decode())


def mapped(fragment: str):
    def ready(pid, data):
        try:
            return fragment in Path(f"/proc/{pid}/maps").read_text()
        except OSError:
            return False
    return ready


def running(pid, data):
    try:
        return daemon_status(data)["state"] == "running"
    except ControlError:
        return False


INSTANTS = {  # the phases of a start, each recognised by what the process has done by then
    "pydantic": mapped("pydantic_core"),
    "numpy": mapped("numpy"),
    "mujoco": mapped("mujoco"),
    "store_opened": lambda pid, data: (data / "logs" / "cell.jsonl").exists(),
    "running": running,
}


@pytest.mark.parametrize("instant", list(INSTANTS))
def test_sigint_at_any_instant_exits_130_in_one_line(tmp_path, instant):
    out = sigint_at(tmp_path, instant, INSTANTS[instant])
    assert out.returncode == 130, out.stderr
    assert one_error_line(out.stderr) == "cell: interrupted"
    if instant == "running":  # a graceful stop: parked, store closed
        assert [e["event"] for e in events(tmp_path / instant)][-2:] == ["stopping", "stopped"]
