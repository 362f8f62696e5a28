"""The `Poke` record and the `store` package's boundaries: a Poke written is the Poke read back, the record's
columns have one home, readers read through `store`, and `store` imports nothing else of ours."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, frame, make_poke
from store import COLUMNS, AsyncWriter, Poke, Store, StoreReader, read_frame
from store.record import STORE_COLUMNS


def test_a_poke_comes_back_as_it_was_written(tmp_path):
    poke = make_poke(episode=9)
    with Store.open(tmp_path, cell_id="c1") as s:
        uid = s.append(poke)
    with StoreReader.open(tmp_path) as r:
        (rec,) = list(r.records())
        back = rec.poke(check_hash=True)
    assert rec.split == "test" == poke.split and rec.width == 8 and rec.height == 6
    assert back.uid == uid and back.cell_id == "c1"
    for f in dataclasses.fields(Poke):
        want, got = getattr(poke, f.name), getattr(back, f.name)
        if f.name in ("uid", "cell_id"):
            continue
        if isinstance(want, np.ndarray):
            assert np.array_equal(np.asarray(got), want, equal_nan=True), f.name
        else:
            assert got == want, f.name


def test_a_sparse_poke_reads_back_as_its_fields_defaults(tmp_path):
    """A NULL column reads back as its field's default: no pixels, contact, joints or ground truth."""
    poke = make_poke(g=None, cmd=None, z=None, z_cam=None, contact=None, q=None, force=None, vacuum=None,
                     gt_z_cam=None, gt_depth=None, gt_seg=None, extra={})
    with Store.open(tmp_path, cell_id="c1") as s:
        s.append(poke)
    with StoreReader.open(tmp_path) as r:
        back = next(iter(r.records())).poke()
    for name in ("g", "cmd", "z", "z_cam", "contact", "q", "force", "vacuum", "gt_z_cam", "gt_depth", "gt_seg"):
        assert getattr(back, name) is None, name
    assert back.extra == {} and back.y == 1 and back.episode == 0 and back.T_base_cam.shape == (4, 4)


def test_the_record_has_one_set_of_columns():
    """Every value a Poke carries has its column; the store fills in the rest."""
    cols = make_poke().columns()
    assert set(cols) | {"uid", "cell_id"} | set(STORE_COLUMNS) == set(COLUMNS)
    assert set(make_poke(uid="u", cell_id="c").columns()) == set(COLUMNS) - set(STORE_COLUMNS)


def test_the_async_writer_returns_each_submitted_pokes_uid(tmp_path):
    with Store.open(tmp_path, cell_id="c") as s:
        w = AsyncWriter(s)
        uids = [w.submit(make_poke(seed=i)) for i in range(3)]
        uids.append(w.submit(make_poke(uid="f" * 32)))
        with pytest.raises(TypeError, match="the Poke's own"):
            w.submit(make_poke(), *frame())
        w.close()
        assert [r.uid for r in s.records()] == uids and uids[-1] == "f" * 32
        assert s.verify() == []


def test_rows_select_what_their_readers_ask_for(tmp_path):
    with Store.open(tmp_path, cell_id="c") as s:
        for i in range(6):
            s.append(make_poke(episode=i, reason="travel_limit" if i == 2 else "force", y=0,
                               g=None if i == 3 else (1.0, 2.0)))
    with StoreReader.open(tmp_path) as r:
        assert len(r) == 6 and r.last_id() == 6
        assert [x["id"] for x in r.rows(("id",), labelled=True, exclude_reasons=("travel_limit",))] == [1, 2, 5, 6]
        assert [x["id"] for x in r.rows(("id",), after_id=2, max_id=4)] == [3, 4]
        assert r.rows(("id", "q"), limit=1) == [{"id": 1, "q": list(np.arange(6.0))}]
        assert r.next_record(6) is None and r.next_record(5).id == 6
        with pytest.raises(ValueError, match="colour"):
            r.rows(("colour",))
        rec = r.next_record(0)
        assert set(read_frame(tmp_path, rec.frame_file, keys=("depth",))) == {"depth"}


def test_store_imports_nothing_else_of_ours():
    code = ("import sys, store; ours = {'cell', 'drivers', 'kinematics', 'model', 'sim_drivers', 'torch'}; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ours))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"
