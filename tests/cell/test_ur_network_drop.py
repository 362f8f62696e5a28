"""Networks that drop: a silent cable pull (no packets, no socket closes) or a closed socket, mid-transit and
mid-descent, under `cell run` through unmodified ur_rtde against the UR emulator (issue 25, point 2): the host
neither hangs nor crashes; it pauses with one line within 2 s of the drop, and nothing moves the arm.

ur_rtde fixes the ports: these tests must not run in parallel with other emulator tests."""

import time

import pytest

pytest.importorskip("rtde_control")
pytest.importorskip("mujoco")

from conftest import cell_status, wait_until  # noqa: E402
from test_ur_stops import _start, still  # noqa: E402

# s from the drop to the pause in the cell's log: the bound. The driver's share is its staleness
# limit (drivers.ur_connection.STALE_S, 0.5 s) or a call's deadline (CALL_TIMEOUT_S, 1 s).
PAUSE_WITHIN_S = 2.0


@pytest.fixture()
def lone_cell(tmp_path):
    """A cell of its own for one network drop: the drop is the end of it (see the network test)."""
    c = _start(tmp_path)
    try:
        yield c
    finally:
        c.em.admin("cable", pulled=False)
        c.stop()
        c.em.stop()


# Two of the four in the default run (the suite's budget), each way of dropping once: the other two are slow.
@pytest.mark.parametrize("when, how", [("descent", "silent pull"), ("transit", "closed socket"),
                                       pytest.param("transit", "silent pull", marks=pytest.mark.slow),
                                       pytest.param("descent", "closed socket", marks=pytest.mark.slow)])
def test_a_network_drop_pauses_the_cell_within_2_s_with_one_line(lone_cell, how, when):
    """The drop's outcome on the host only, the network left down: its return is tests/cell/test_ur_network_return.py's
    (ur_rtde 1.6.5's own reconnect crashed the host there, until the control interface moved to a child process)."""
    cell, em = lone_cell, lone_cell.em
    cell.wait_for_motion(descent=when == "descent")
    t = time.time()
    if how == "silent pull":
        em.admin("cable", pulled=True)
    else:
        em.admin("drop_connections", outage=30.0)  # sockets closed, the ports refusing for the rest of the test
    e = cell.pause_after(t)
    late = e["t"] - t
    assert e["reason"].startswith("connection lost") and "\n" not in e["reason"], e["reason"]
    assert late <= PAUSE_WITHIN_S, f"paused {late:.2f} s after the drop: {e['reason']}"
    # The controller carries on the move it had (a transit moveL ends at its target; a descent's watchdog, no
    # longer kicked, has stopped it); then nothing moves the arm: the host sends nothing
    wait_until(lambda: em.admin("status")["motion"] is None, 30, "the arm at rest")
    _, st = still(em, 2.0)
    assert st["safety_mode"] == 1, st["messages"]
    assert cell.proc.poll() is None, cell.output()  # neither crashed nor hung: it answers
    assert (cell_status(cell.data) or {}).get("state") == "paused"
