"""bench/label_pixel.py (cell.evaluation.label_pixel): the cup's physics read at g, at the commanded pixel and on the
true depth, on a store's train split, each paired against the best reading of the masked sensor at g."""

from __future__ import annotations

import pytest

from cell.evaluation.label_pixel import READINGS, REFERENCE, main, measure
from conftest import synthetic_store
from model.geometry import META_KEY
from model.synthetic import synthetic_geometry
from store import Store

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_readings_at_g_at_the_command_and_on_the_true_depth(tmp_path, capsys):
    root = synthetic_store(tmp_path / "s", 40, 32, 5)
    with Store.open(root) as s:
        s.set_meta(META_KEY, synthetic_geometry(32).to_meta())
    res = measure([str(root)], "train", n_boot=200)
    rows = {(r["reading"], r["depth"]): r for r in res["rows"]}
    assert set(rows) == {(k, d) for k in READINGS for d in ("masked sensor", "true depth")}
    assert rows[REFERENCE]["ratio"][0] == pytest.approx(1.0)
    # the synthetic store pokes where it commands: the readings at g and at the command are the same
    for d in ("masked sensor", "true depth"):
        assert rows[("visible@cmd", d)]["rmse_mm"] == pytest.approx(rows[("visible@g", d)]["rmse_mm"], rel=1e-9)
    assert all(r["ci_mm"][0] <= r["rmse_mm"] <= r["ci_mm"][1] for r in res["rows"])
    assert main([str(root), "--bootstrap", "50", "--out", str(tmp_path / "o.json")]) == 0
    assert "crossings@g | true depth" in capsys.readouterr().out and (tmp_path / "o.json").is_file()


def test_a_store_without_the_cells_geometry_is_named(tmp_path):
    root = synthetic_store(tmp_path / "s", 12, 32, 4)
    with pytest.raises(SystemExit, match="cell_geometry|geometry"):
        measure([str(root)], "train", n_boot=50)
