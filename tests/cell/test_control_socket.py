"""The control socket under hostile and careless clients (issue 10, items 6-8).

A real ControlServer on a real Unix socket in tmp_path; for the daemon's answers, a real Daemon on the
instant drivers. Every wait is bounded by a socket timeout, so a jammed server fails a test, never hangs it.
"""

import json
import os
import socket
import threading
import time

import pytest

from cell.config import load_config
from cell.control import ControlError, ControlServer, request, socket_path
from cell.daemon import Daemon
from cell.hardware import build_hardware
from conftest import cli, instant_dict, wait_for, write_config

FAST = 2.0  # a well-behaved client's request must be answered within this, whatever else is connected


# ------------------------------------------------------------------------------------------ helpers
class Recorder:
    """A handler shaped like Daemon.handle: `req.get`, so a non-object request used to kill the thread."""

    def __init__(self):
        self.seen = []

    def __call__(self, req):
        cmd = req.get("cmd")
        self.seen.append(cmd)
        if cmd == "boom":
            raise RuntimeError("handler bug")
        if cmd == "unserialisable":
            return {"ok": True, "x": object()}
        return {"ok": True, "state": "running", "cmd": cmd}


@pytest.fixture
def server(tmp_path):
    handler = Recorder()
    srv = ControlServer(tmp_path, handler).start()
    yield tmp_path, handler
    srv.close()


def connect(data_dir, timeout=FAST):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    s.connect(str(socket_path(data_dir)))
    return s


def read_reply(s):
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = s.recv(65536)
        if not chunk:
            break
        buf += chunk
    return buf


def raw(data_dir, payload: bytes, timeout=FAST):
    """Send bytes as they are, return the parsed reply (None when the server closed without one)."""
    with connect(data_dir, timeout) as s:
        s.sendall(payload)
        got = read_reply(s)
    return json.loads(got) if got else None


def still_serving(data_dir):
    assert request(data_dir, "status", timeout=FAST)["cmd"] == "status"
    assert request(data_dir, "stop", timeout=FAST)["cmd"] == "stop"


# ------------------------------------------------------------- item 6: any request gets an answer
MALFORMED = {"array": b"[]\n", "null": b"null\n", "string": b'"status"\n', "number": b"5\n", "bool": b"true\n",
             "wrapped": b'[{"cmd": "stop"}]\n', "binary": b"\xff\xfe\xfa\x80\n", "latin1": b'{"cmd": "st\xe9tus"}\n',
             "not_json": b"{not json\n", "empty": b"\n", "deep": b"[" * 4000 + b"\n"}


@pytest.mark.parametrize("payload", list(MALFORMED.values()), ids=list(MALFORMED))
def test_a_malformed_request_gets_an_error_from_a_server_that_lives_on(server, payload):
    data, handler = server
    reply = raw(data, payload)
    assert reply is not None and reply["ok"] is False and reply["error"].startswith("bad request: ")
    assert "stop" not in handler.seen  # a bad request is never half-obeyed
    still_serving(data)


def test_every_malformed_request_in_a_row_then_stop(server):
    data, handler = server
    for payload in (b"[]\n", b"null\n", b'"status"\n', b"5\n", b"\xff\n"):
        assert raw(data, payload)["ok"] is False
    still_serving(data)


def test_a_handler_that_raises_is_an_error_reply_not_a_dead_thread(server):
    data, handler = server
    for cmd in ("boom", "unserialisable"):
        with pytest.raises(ControlError, match="bad request: "):
            request(data, cmd, timeout=FAST)
    still_serving(data)


def test_request_without_newline_is_answered_at_eof(server):
    data, _ = server
    with connect(data) as s:
        s.sendall(b'{"cmd": "status"}')
        s.shutdown(socket.SHUT_WR)
        assert json.loads(read_reply(s))["cmd"] == "status"


# ------------------------------------------------------------------ item 7: nobody jams the socket
def test_a_slow_client_does_not_block_others(server):
    data, _ = server
    stop = threading.Event()
    outcome = {}

    def trickle():  # one byte every 1.5 s, forever
        with connect(data, timeout=10) as s:
            try:
                for b in b'{"cmd": "status"}\n':
                    s.sendall(bytes([b]))
                    if stop.wait(1.5):
                        return
                    outcome["sent"] = outcome.get("sent", 0) + 1
            except OSError as exc:  # the server gave up on it
                outcome["error"] = exc
            outcome["reply"] = read_reply(s)

    t = threading.Thread(target=trickle, daemon=True)
    t.start()
    time.sleep(0.3)  # the trickler is connected and has sent its first byte
    try:
        for _ in range(3):
            still_serving(data)
            time.sleep(0.5)
    finally:
        stop.set()
        t.join(10)
    # The server gave the trickler a deadline: it got an error reply long before sending its whole line.
    assert outcome.get("sent", 0) < 5
    assert b"bad request" in outcome.get("reply", b"")


def test_idle_clients_do_not_block_others(server):
    data, _ = server
    idle = [connect(data) for _ in range(5)]
    try:
        still_serving(data)
        # Each idle connection is closed by the server within its deadline, with a reason.
        for s in idle:
            got = read_reply(s)
            assert b"bad request" in got and b"within" in got
    finally:
        for s in idle:
            s.close()


def test_a_32_mb_line_is_refused_after_reading_at_most_the_limit(server):
    data, handler = server
    s = connect(data)
    sent, chunk = 0, b"x" * 65536
    try:
        with s:
            try:
                while sent < 32 << 20:
                    sent += s.send(chunk)
            except OSError:  # broken pipe: the server closed after the limit
                pass
            reply = json.loads(read_reply(s))
    finally:
        s.close()
    assert reply["ok"] is False and "too large" in reply["error"]
    assert sent < 4 << 20, f"the server swallowed {sent} bytes of a line it had to refuse"
    assert handler.seen == []
    still_serving(data)


def test_many_connections_at_once_do_not_block_others(server):
    data, _ = server
    flood = []
    for _ in range(300):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.setblocking(False)
        if s.connect_ex(str(socket_path(data))) == 0:
            flood.append(s)
        else:
            s.close()  # the backlog is full: that is the flood doing its job
    try:
        assert len(flood) >= 8
        still_serving(data)
    finally:
        for s in flood:
            s.close()
    still_serving(data)


def test_stop_gets_through_while_every_kind_of_hostile_client_is_connected(server):
    data, handler = server
    hostile = [connect(data) for _ in range(3)]
    hostile[0].sendall(b'{"cmd": ')            # half a request, then silence
    hostile[1].sendall(b"[]\n")                # not an object
    try:
        t0 = time.monotonic()
        assert request(data, "stop", timeout=FAST)["cmd"] == "stop"
        assert time.monotonic() - t0 < FAST
    finally:
        for s in hostile:
            s.close()


def test_the_client_bounds_what_it_reads(tmp_path):
    """A daemon (or impostor) that streams an endless reply, or none, costs the CLI bounded memory and time."""
    path = socket_path(tmp_path)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(4)
    mode = {"m": "flood"}

    def fake():
        while True:
            try:
                c, _ = listener.accept()
            except OSError:
                return
            with c:
                c.settimeout(5)
                try:
                    c.recv(4096)
                    if mode["m"] == "flood":
                        for _ in range(256):  # 16 MB, no newline
                            c.sendall(b"x" * 65536)
                    elif mode["m"] == "silent":
                        c.recv(1)  # no answer until the client gives up and hangs up (not a fixed sleep, which raced the next request)
                    elif mode["m"] == "list":
                        c.sendall(b"[1, 2]\n")
                except OSError:
                    pass

    t = threading.Thread(target=fake, daemon=True)
    t.start()
    try:
        with pytest.raises(ControlError, match="too large"):
            request(tmp_path, "status", timeout=FAST)
        mode["m"] = "silent"
        with pytest.raises(ControlError, match="did not answer"):
            request(tmp_path, "status", timeout=1.0)
        mode["m"] = "list"
        with pytest.raises(ControlError, match="not a JSON object"):
            request(tmp_path, "status", timeout=FAST)
    finally:
        listener.close()


# ------------------------------------------------- item 8: the daemon says why it will not obey
def state(d):
    return request(d.data_dir, "status", timeout=FAST)["state"]


@pytest.fixture
def daemon(tmp_path):
    """A daemon on instant drivers in a thread, as in test_daemon.py."""
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    d = Daemon(cfg, hardware=build_hardware(cfg), status_stream=open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    wait_for(lambda: socket_path(d.data_dir).exists() and state(d) == "running", what="running")
    yield d
    t.join(0.5)  # a test that stopped it: let it finish
    if t.is_alive():
        try:
            request(d.data_dir, "stop", timeout=FAST)
        except ControlError:  # it was on its way out already
            pass
        t.join(10)
    assert not t.is_alive()


def test_pause_or_resume_while_awaiting_a_reset_says_why_not(daemon):
    d = daemon
    request(d.data_dir, "reset-bins")
    wait_for(lambda: state(d) == "awaiting_reset", what="awaiting reset")
    for cmd in ("pause", "resume"):
        with pytest.raises(ControlError, match=r"awaiting a bin reset.*cell reset-bins --confirm"):
            request(d.data_dir, cmd)
    out = cli("pause", "--data", str(d.data_dir))
    assert out.returncode == 1 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and "awaiting a bin reset" in out.stderr and "Traceback" not in out.stderr
    time.sleep(0.2)  # nothing was queued behind the refusals
    assert state(d) == "awaiting_reset"
    # A second reset request while one is pending is no error: the operator is just re-reading the steps.
    assert "already" in request(d.data_dir, "reset-bins")["message"]
    out = cli("reset-bins", "--confirm", "--data", str(d.data_dir))
    assert out.returncode == 0 and "reset confirmed" in out.stdout
    wait_for(lambda: state(d) == "running", what="running after the reset")


def test_confirm_without_a_pending_reset_is_an_error(daemon):
    d = daemon
    with pytest.raises(ControlError, match="no bin reset is pending"):
        request(d.data_dir, "confirm-reset")
    out = cli("reset-bins", "--confirm", "--data", str(d.data_dir))
    assert out.returncode == 1 and "reset confirmed" not in out.stdout
    assert out.stderr.count("\n") == 1 and "no bin reset is pending" in out.stderr
    assert state(d) == "running"


def test_reset_then_confirm_at_once_is_accepted(daemon):
    """`cell reset-bins --yes` confirms before the main thread has parked: judged on the queued state."""
    d = daemon
    ep = request(d.data_dir, "status")["episode"]
    request(d.data_dir, "reset-bins")
    request(d.data_dir, "confirm-reset")
    wait_for(lambda: request(d.data_dir, "status")["episode"] == ep + 1 and state(d) == "running",
             what="new episode")


def test_a_command_the_state_already_obeys_says_so(daemon):
    d = daemon
    r = request(d.data_dir, "resume")
    assert r["message"] == "the cell is already running" and r["state"] == "running"
    assert request(d.data_dir, "pause")["accepted"] == "pause"
    r = request(d.data_dir, "pause")  # judged on the queued pause, maybe before the main thread applied it
    assert r["message"].startswith("the cell is already paus")
    wait_for(lambda: state(d) == "paused", what="paused")
    assert "already paused" in request(d.data_dir, "pause")["message"]
    out = cli("pause", "--data", str(d.data_dir))
    assert out.returncode == 0 and "already paused" in out.stdout
    with pytest.raises(ControlError, match="no bin reset is pending"):
        request(d.data_dir, "confirm-reset")
    assert request(d.data_dir, "resume")["accepted"] == "resume"
    wait_for(lambda: state(d) == "running", what="running again")


def test_non_object_requests_to_a_real_daemon_then_stop(daemon):
    d = daemon
    for payload in (b"[]\n", b"null\n", b'"status"\n', b"5\n", b"\xff\xfe\n"):
        reply = raw(d.data_dir, payload)
        assert reply["ok"] is False and reply["error"].startswith("bad request: ")
    assert state(d) == "running"
    out = cli("stop", "--data", str(d.data_dir))
    assert out.returncode == 0, out.stderr


def test_after_stop_other_commands_are_refused(tmp_path):
    """The decision table on a daemon that is not running its loop: nothing is applied, all is queued."""
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    d = Daemon(cfg, hardware=build_hardware(cfg), status_stream=open(os.devnull, "w"))
    try:
        d.state = "running"
        assert d.handle({"cmd": "stop"})["ok"]
        for cmd in ("pause", "resume", "reset-bins", "confirm-reset"):
            r = d.handle({"cmd": cmd})
            assert r["ok"] is False and "stopping" in r["error"], (cmd, r)
        assert d.handle({"cmd": "stop"})["ok"]
        assert d.handle([]) ["ok"] is False and d.handle({"cmd": ["x"]})["ok"] is False
    finally:
        d.loop.close()
        d.store.close()
        d.log.close()
