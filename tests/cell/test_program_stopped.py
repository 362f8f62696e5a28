"""A stalled host: the controller's watchdog ends the motion program mid-motion (drivers.base.ProgramStopped).
The arm has stopped on the controller's side and the next motion restarts the program, so the daemon rides
one out: no label from the cut-short poke, a restart, and collection goes on. Three in a row mean the host
cannot keep up, and the cell pauses with a message that says so."""

import os
import threading
import time

from cell.config import load_config
from cell.control import request
from cell.daemon import MAX_PROGRAM_STOPS, Daemon
from cell.hardware import build_hardware
from conftest import daemon_status, instant_dict, wait_for, write_config
from drivers.base import ProgramStopped
from store import Store


def _daemon(tmp_path, stops: int):
    """A daemon on instant drivers whose descents are cut short `stops` times in a row, once picks began."""
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    hw = build_hardware(cfg)
    descend, left, recovers = hw.arm.descend_until_contact, {"n": 0}, []

    def stalled(*a, **k):
        if left["n"] > 0:
            left["n"] -= 1
            raise ProgramStopped("descend_until_contact: the control script stopped mid-descent (test)")
        return descend(*a, **k)
    hw.arm.descend_until_contact = stalled
    recover = hw.arm.recover
    hw.arm.recover = lambda: (recovers.append(time.time()), recover())[1]
    d = Daemon(cfg, hardware=hw, status_stream=open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    wait_for(lambda: daemon_status(d.data_dir).get("picks", 0) >= 2, what="first picks")
    left["n"] = stops
    return d, t, left, recovers


def _stop(d, t):
    if t.is_alive():
        request(d.data_dir, "stop")
        t.join(10)


def test_one_program_stop_is_ridden_out(tmp_path):
    d, t, left, recovers = _daemon(tmp_path, stops=1)
    try:
        wait_for(lambda: left["n"] == 0, what="the cut-short descent")
        n = daemon_status(d.data_dir)["picks"]
        wait_for(lambda: daemon_status(d.data_dir).get("picks", 0) >= n + 3, what="picks after the program stop")
        assert daemon_status(d.data_dir)["state"] == "running" and len(recovers) == 1  # the program was restarted once
    finally:
        _stop(d, t)
    with Store.open(d.data_dir, readonly=True) as s:
        assert s.verify() == []
    events = (d.data_dir / "logs" / "cell.jsonl").read_text()
    assert events.count('"program_stopped"') == 1


def test_program_stops_in_a_row_pause_the_cell(tmp_path):
    d, t, left, _ = _daemon(tmp_path, stops=MAX_PROGRAM_STOPS)
    try:
        s = wait_for(lambda: (s := daemon_status(d.data_dir)).get("state") == "paused" and s, what="the pause")
        assert f"stopped the motion program {MAX_PROGRAM_STOPS} times in a row" in s["reason"], s["reason"]
        assert "overloaded" in s["reason"]
    finally:
        _stop(d, t)


def test_a_protective_stop_the_receive_interface_shows_late_is_not_a_program_stop():
    """ur_rtde's control interface sees the program end a few RTDE packages before its receive interface shows
    the protective stop that ended it: the driver looks again before it calls the end a program stop (which
    the daemon rides out by restarting the script, and a stopped arm refuses that)."""
    from drivers.base import ProtectiveStop
    from drivers.ur import STOP_SETTLE_S, URArm

    class Connection:
        ended_by_host = True  # this host's silence tripped its watchdog (see the next test for the other case)

        def __init__(self, shows_after):
            self.t0, self.shows_after = time.monotonic(), shows_after

        def program_running(self):
            return False

        def silence(self):
            return "this host's longest silence was 5 ms, its RTDE watchdog allows 50 ms"

        def stopped(self):
            return self.shows_after is not None and time.monotonic() - self.t0 >= self.shows_after

        def describe_state(self):
            return "safety mode PROTECTIVE_STOP"

    arm = URArm.__new__(URArm)
    arm._conn = Connection(shows_after=STOP_SETTLE_S / 3)
    assert isinstance(arm._program_ended("moveL: the control script stopped mid-move"), ProtectiveStop)
    arm._conn = Connection(shows_after=None)  # a watchdog stop: the arm is not stopped
    t0 = time.monotonic()
    err = arm._program_ended("moveL: the control script stopped mid-move")
    assert type(err) is ProgramStopped and "control script stopped" in str(err)
    assert time.monotonic() - t0 >= STOP_SETTLE_S
    # The host kicked its watchdog in time: the program was ended by someone else (the pendant's Stop): not a
    # program stop to ride out, and nothing restarts it until recover()
    from drivers.base import StoppedOnController
    arm._conn.ended_by_host, arm._foreign_stop = False, None
    err = arm._program_ended("moveL: the control script stopped mid-move")
    assert type(err) is StoppedOnController and str(err).startswith("program stopped on the controller")
    assert arm._foreign_stop == str(err)


def test_a_program_stopped_on_the_controller_pauses_the_cell_where_the_arm_is_until_resume(tmp_path):
    """A person's Stop or Pause (drivers.base.StoppedOnController): no restart, no park (no motion at all: a
    park would rise and go home), one line; `cell resume` recovers and the cell carries on."""
    from drivers.base import StoppedOnController

    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    hw = build_hardware(cfg)
    descend, left, recovers, moves = hw.arm.descend_until_contact, {"n": 0}, [], []

    def stopped(*a, **k):
        if left["n"] > 0:
            left["n"] -= 1
            raise StoppedOnController("program stopped on the controller: descend_until_contact: stopped on the "
                                      "pendant (test)")
        return descend(*a, **k)
    hw.arm.descend_until_contact = stopped
    recover = hw.arm.recover
    hw.arm.recover = lambda: (recovers.append(time.time()), recover())[1]
    for name in ("move_to", "move_joints", "move_to_while"):
        real = getattr(hw.arm, name)
        setattr(hw.arm, name, lambda *a, _real=real, **k: (moves.append(time.time()), _real(*a, **k))[1])
    d = Daemon(cfg, hardware=hw, status_stream=open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        wait_for(lambda: daemon_status(d.data_dir).get("picks", 0) >= 2, what="first picks")
        left["n"] = 1
        s = wait_for(lambda: (s := daemon_status(d.data_dir)).get("state") == "paused" and s, what="the pause")
        assert s["reason"].startswith("program stopped on the controller") and "\n" not in s["reason"]
        n_moves = len(moves)
        time.sleep(0.5)
        assert len(moves) == n_moves and recovers == []  # the arm stays where the person stopped it
        request(d.data_dir, "resume")
        n = daemon_status(d.data_dir)["picks"]
        wait_for(lambda: daemon_status(d.data_dir).get("picks", 0) >= n + 2, what="picks after the resume")
        assert len(recovers) == 1
    finally:
        _stop(d, t)
