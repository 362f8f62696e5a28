"""Pokes and seals per cell-hour over the store's most recent records (`cell status`), timed by the records' own
frame stamps: each record keeps when its frame was exposed (extra["frame_timestamp"], on the camera's clock:
the simulated world's time in sim, the host's wall clock on a live cell), and the frames of two records in a
row lie one attempt apart (the earlier record's poke, and any bin swap after it). Unlike the daemon's session
rate this survives restarts and reads the same store the training reads.
"""

from __future__ import annotations

from typing import Any

WINDOW = 200  # records: the most recent ones the rates are over
# s: a gap between two frames longer than any attempt (a slow poke takes ~10 s, a timed-out one under a minute):
# the cell stood paused, stopped or awaiting a bin reset, which is not cell time
BREAK_S = 300.0
CLOCK = "the records' frame stamps (simulated time in sim, the host's clock on hardware)"


def _stamp(row: dict) -> tuple | None:
    """(when the poke took its frame up, the frame's number, whether the frame served a poke before, the camera,
    its stamp domain): a fresh frame's exposure, or for a frame a missed poke left (extra["frame_reused"], one
    number for several records) the camera's clock when the loop took it up again (extra["attempt_timestamp"])."""
    e = row.get("extra") or {}
    ts, n = e.get("frame_timestamp"), e.get("frame_number")
    reused = bool(e.get("frame_reused"))
    if reused:
        ts = e.get("attempt_timestamp")
    if not isinstance(ts, (int, float)) or not isinstance(n, int):
        return None  # a record without a camera's stamp (a person's import, an old format): no timing
    return float(ts), n, reused, e.get("camera_serial"), e.get("frame_timestamp_domain")


def recent_rates(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Over `rows` (records in id order, with `y` and `extra`): the gaps between consecutive records' frames on
    one clock (same camera and stamp domain, the stamp going up and the frame number too, or the same for a frame
    a missed poke left: a restart resets them) and no longer than BREAK_S sum to the cell time; each such gap is
    one poke, a seal where that record's y is 1."""
    pokes = seals = breaks = 0
    cell_s = 0.0
    for a, b in zip(rows, rows[1:]):
        sa, sb = _stamp(a), _stamp(b)
        if (sa is None or sb is None or sa[3:] != sb[3:] or sb[1] < sa[1] or (sb[1] == sa[1] and not sb[2])
                or not 0 < sb[0] - sa[0] <= BREAK_S):
            breaks += 1
            continue
        cell_s += sb[0] - sa[0]
        pokes += 1
        seals += int(a.get("y") == 1)
    hours = cell_s / 3600
    return {"records": len(rows), "pokes": pokes, "seals": seals, "cell_seconds": cell_s, "breaks": breaks,
            "pokes_per_cell_hour": pokes / hours if hours > 0 else None,
            "seals_per_cell_hour": seals / hours if hours > 0 else None, "clock": CLOCK}


def store_rates(store, window: int = WINDOW) -> dict[str, Any]:
    """`recent_rates` over the last `window` records of `store` (a store.StoreReader or Store)."""
    last = store.last_id()
    return recent_rates(store.rows(["y", "extra"], after_id=max(0, last - window)))
