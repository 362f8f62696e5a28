"""The daemon's states and their one table of transitions (`cell.daemon.TRANSITIONS`): every change the
daemon makes is in it, a change outside it is a bug that raises, and the status still spells each state
as a plain string."""

import json
import os
import threading

import pytest

from cell.config import load_config
from cell.control import request
from cell.daemon import COMMANDS, TRANSITIONS, Daemon, DaemonState, IllegalTransition
from cell.hardware import build_hardware
from conftest import instant_dict, wait_for, write_config
from drivers.base import DriverError

S = DaemonState


def state(d):
    return request(d.data_dir, "status")["state"]


def test_states_keep_their_status_spelling():
    assert [s.value for s in S] == ["starting", "running", "paused", "awaiting_reset", "stopping", "stopped"]
    assert json.dumps({"state": S.AWAITING_RESET}) == '{"state": "awaiting_reset"}'
    assert f"[{S.PAUSED}]" == "[paused]" and S.RUNNING == "running" and S("stopped") is S.STOPPED


def test_the_transition_table_covers_every_state_with_every_command():
    assert set(TRANSITIONS) == set(S)
    assert not TRANSITIONS[S.STOPPED] and not TRANSITIONS[S.STOPPING]  # nothing comes after the end
    assert all(S.STOPPED in TRANSITIONS[s] for s in S if s not in (S.STOPPING, S.STOPPED))
    assert not any(S.STARTING in to or S.STOPPING in to for to in TRANSITIONS.values())
    assert set(COMMANDS) == {"pause", "resume", "stop", "reset-bins", "confirm-reset"}
    for cmd, (acts_in, leads_to) in COMMANDS.items():
        for s in acts_in:  # what a command does is an allowed transition (a stop ends in STOPPED)
            assert (S.STOPPED if leads_to == S.STOPPING else leads_to) in TRANSITIONS[s], (cmd, s)


@pytest.fixture
def idle_daemon(tmp_path):
    """A daemon that never runs its loop: its state is set by hand."""
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    d = Daemon(cfg, hardware=build_hardware(cfg), status_stream=open(os.devnull, "w"))
    yield d
    d.loop.close()
    d.store.close()
    d.log.close()


def test_an_illegal_transition_is_refused_leaving_the_state_as_it_was(idle_daemon):
    d = idle_daemon
    for frm in S:
        for to in S:
            d.state, d.fault = frm, "before"
            if to in TRANSITIONS[frm]:
                d._set_state(to, "after")
                assert (d.state, d.fault) == (to, "after")
            else:
                with pytest.raises(IllegalTransition, match=f"{frm} -> {to}"):
                    d._set_state(to, "after")
                assert (d.state, d.fault) == (frm, "before")
    d.state = "running"  # a plain string is read as its state
    with pytest.raises(IllegalTransition):
        d._set_state(S.STARTING, None)


def test_a_resume_sent_once_a_failed_resume_shows_is_queued_not_taken_for_resuming(idle_daemon, monkeypatch):
    """The status says "cannot resume" the moment the failed resume's state is set; an operator's resume sent
    then is accepted and carried out. (The pending list once lost the failed resume only after the status was
    published, so a resume in between was answered "already resuming" and dropped: CI saw it.)"""
    d = idle_daemon
    d.state = S.PAUSED
    d.hw.arm.stopped = True  # a protective stop, as the instant arm keeps one
    recover = d.hw.arm.recover

    def fail_once():
        d.hw.arm.recover = recover
        raise DriverError("the arm will not unlock yet")
    monkeypatch.setattr(d.hw.arm, "recover", fail_once)
    answers = []
    publish = d._publish

    def publish_and_resume(force=False):
        publish(force)
        if d.fault and d.fault.startswith("cannot resume") and not answers:
            answers.append(d.handle({"cmd": "resume"}))  # the operator reads the status and resumes again
    monkeypatch.setattr(d, "_publish", publish_and_resume)
    assert d.handle({"cmd": "resume"}).get("accepted") == "resume"
    d._apply(d.commands.get_nowait())
    assert d.state == S.PAUSED and answers and answers[0].get("accepted") == "resume", answers
    d._apply(d.commands.get_nowait())
    assert d.state == S.RUNNING and not d.hw.arm.stopped and d._pending_cmds == []


def test_every_transition_a_running_daemon_makes_is_in_the_table(tmp_path, monkeypatch):
    """Start, pause, resume, a protective stop, a failed and a good resume, a camera fault, a bin reset,
    stop: each change of state is recorded on its way through the table's check."""
    seen = []
    check = Daemon._check_transition

    def record(self, to):
        seen.append((S(self.state), S(to)))
        return check(self, to)

    monkeypatch.setattr(Daemon, "_check_transition", record)
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    hw = build_hardware(cfg)
    d = Daemon(cfg, hardware=hw, status_stream=open(os.devnull, "w"))
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        wait_for(lambda: state(d) == "running" and d.session_picks >= 2, what="first picks")
        request(d.data_dir, "pause")
        wait_for(lambda: state(d) == "paused", what="paused")
        request(d.data_dir, "resume")
        wait_for(lambda: state(d) == "running", what="resumed")
        hw.arm.inject_protective_stop()
        wait_for(lambda: state(d) == "paused", what="protective stop")
        recover = hw.arm.recover

        def fail_once():
            hw.arm.recover = recover
            raise DriverError("the arm will not unlock yet")
        hw.arm.recover = fail_once
        request(d.data_dir, "resume")
        wait_for(lambda: (request(d.data_dir, "status")["reason"] or "").startswith("cannot resume"),
                 what="a failed resume")
        request(d.data_dir, "resume")
        wait_for(lambda: state(d) == "running", what="resumed after the protective stop")
        hw.camera.inject_timeouts(100)
        wait_for(lambda: state(d) == "paused", what="camera fault")
        hw.camera.timeouts = 0
        request(d.data_dir, "reset-bins")  # from paused
        wait_for(lambda: state(d) == "awaiting_reset", what="awaiting reset")
        request(d.data_dir, "confirm-reset")
        wait_for(lambda: state(d) == "running", what="running after the reset")
        request(d.data_dir, "reset-bins")  # from running
        wait_for(lambda: state(d) == "awaiting_reset", what="awaiting reset again")
        request(d.data_dir, "stop")
        t.join(10)
    finally:
        if t.is_alive():
            d._stop_requested = True
            t.join(10)
    assert not t.is_alive() and d.state == S.STOPPED
    assert all(to in TRANSITIONS[frm] for frm, to in seen), seen
    assert {(S.STARTING, S.RUNNING), (S.RUNNING, S.PAUSED), (S.PAUSED, S.RUNNING), (S.PAUSED, S.PAUSED),
            (S.PAUSED, S.AWAITING_RESET), (S.AWAITING_RESET, S.RUNNING), (S.RUNNING, S.AWAITING_RESET),
            (S.AWAITING_RESET, S.STOPPED)} <= set(seen)
