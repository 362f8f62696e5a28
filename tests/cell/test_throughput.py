"""Pokes and seals per cell-hour over a store's recent records, from their frames' stamps (cell/throughput.py)."""

import pytest

from cell.throughput import BREAK_S, recent_rates, store_rates


def row(ts, n, y=0, serial="cam", domain="global_time"):
    return {"y": y, "extra": {"frame_timestamp": ts, "frame_number": n, "camera_serial": serial,
                              "frame_timestamp_domain": domain}}


def test_each_gap_between_frames_is_one_poke_and_a_pause_or_restart_is_left_out():
    rows = [row(100.0, 10, y=1), row(109.0, 40), row(118.0, 70, y=1), row(127.0, 95, y=1),  # 3 pokes of 9 s, 2 sealed ...
            row(127.0 + BREAK_S + 1, 900),  # ... a pause longer than any attempt ...
            row(5.0, 3, y=1),  # ... a restart: the clock and the frame counter begin again ...
            row(13.0, 30, y=1), row(21.0, 60, serial="other"),  # ... a sealed poke of 8 s (the earlier record's y); another camera
            {"y": 1, "extra": {}}]  # a record with no stamp (imported)
    r = recent_rates(rows)
    assert (r["records"], r["pokes"], r["seals"], r["breaks"]) == (9, 4, 3, 4), r
    assert r["cell_seconds"] == pytest.approx(3 * 9.0 + 8.0)
    assert r["pokes_per_cell_hour"] == pytest.approx(4 * 3600 / 35.0)
    assert r["seals_per_cell_hour"] == pytest.approx(3 * 3600 / 35.0)


def test_too_few_timed_records_give_no_rate():
    for rows in ([], [row(1.0, 1)], [row(1.0, 1), row(1.0, 2)]):  # a repeated stamp is no time
        r = recent_rates(rows)
        assert r["pokes"] == 0 and r["pokes_per_cell_hour"] is None and r["seals_per_cell_hour"] is None, r


def test_the_window_is_the_stores_latest_records(tmp_path):
    class Store:  # what store_rates reads of a store
        def __init__(self, rows):
            self._rows = rows

        def last_id(self):
            return len(self._rows)

        def rows(self, columns, after_id=0):
            assert set(columns) == {"y", "extra"}
            return self._rows[after_id:]
    rows = [row(10.0 * i, i, y=int(i >= 8)) for i in range(1, 13)]
    r = store_rates(Store(rows), window=4)
    assert (r["records"], r["pokes"], r["seals"]) == (4, 3, 3) and r["cell_seconds"] == pytest.approx(30.0), r


def test_pokes_on_a_frame_a_miss_left_count_from_when_the_loop_took_it_up():
    def reused(taken, n, k):  # the k-th poke on frame n (cell/frame_reuse.py), taken up at `taken`
        r = row(100.0, n)
        r["extra"].update(frame_reused=k, attempt_timestamp=taken)
        return r
    rows = [row(100.0, 10), reused(103.5, 10, 1), reused(107.0, 10, 2), row(111.5, 40, y=1), row(116.0, 70)]
    r = recent_rates(rows)
    assert (r["pokes"], r["seals"], r["breaks"]) == (4, 1, 0), r
    assert r["cell_seconds"] == pytest.approx(16.0)
    # The same frame number without the reuse's mark is a restart's counter, not a poke.
    rows[1] = row(103.5, 10)
    r = recent_rates(rows)
    assert (r["pokes"], r["breaks"]) == (3, 1), r
