"""The benchmarks delete only directories they made (cell.evaluation.bench_collect.fresh_dir and its marker)."""

import pytest

from cell.evaluation.bench_collect import fresh_dir, made_here, prefix_stores
from conftest import make_poke


def test_a_directory_the_benchmark_did_not_make_is_refused_untouched(tmp_path):
    d = tmp_path / "loop" / "consumer_slow"
    d.mkdir(parents=True)
    (d / "notes.txt").write_text("a person's file")
    with pytest.raises(FileExistsError, match="no benchmark made it"):
        fresh_dir(d)
    assert (d / "notes.txt").read_text() == "a person's file"


def test_a_directory_the_benchmark_made_is_emptied_on_a_rerun(tmp_path):
    d = fresh_dir(tmp_path / "loop" / "consumer_slow")
    assert made_here(d).is_file() and not any(d.iterdir())  # the marker lies beside, not in (a store refuses it)
    (d / "partial.sqlite").write_text("an interrupted run's store")
    assert fresh_dir(d) == d and not any(d.iterdir())


def test_a_learning_curve_copy_does_not_delete_a_store_it_did_not_make(tmp_path):
    from store import Store
    src, out = tmp_path / "src", tmp_path / "curve"
    with Store.open(src, cell_id="c") as s:
        for i in range(4):
            s.append(make_poke(episode=i, seed=i))
    foreign = out / "0"
    with Store.open(foreign, cell_id="someone") as s:  # someone's store where the copy would go
        s.append(make_poke(episode=0, seed=9))
    with pytest.raises(FileExistsError):
        prefix_stores([src], 2, out, exclude_reasons=())
    with Store.open(foreign, readonly=True) as s:
        assert len(s) == 1


def test_a_resumable_run_directory_is_reused_only_when_its_own(tmp_path):
    from cell.evaluation.bench_collect import bench_out
    new = bench_out(tmp_path / "new")
    (new / "results.json").write_text("{}")
    assert bench_out(new) == new and (new / "results.json").read_text() == "{}"  # a rerun reuses it
    empty = tmp_path / "empty"
    empty.mkdir()
    assert bench_out(empty) == empty  # an empty directory holds nothing to overwrite
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "results.json").write_text("someone's own")
    with pytest.raises(FileExistsError, match="no benchmark made it"):
        bench_out(theirs)
    assert (theirs / "results.json").read_text() == "someone's own" and not (tmp_path / ".theirs.made-by-benchmark").exists()
