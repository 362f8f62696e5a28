"""`cell benchmark --set`: training overrides for every model of a preset, checked before anything runs."""

import pytest

import cell.evaluation.benchmark as bm
from cell.cli.main import main as cell_main


def test_set_overrides_reach_every_model(tmp_path, monkeypatch):
    seen = {}

    class Stop(Exception):
        pass

    def fake(preset, name, out, seed, sets, say):
        seen.update(train=preset.train, name=name)
        raise Stop
    monkeypatch.setattr(bm, "_Benchmark", fake)
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"x")
    with pytest.raises(Stop):
        bm.run_benchmark("paper-sim", tmp_path / "o", training={"pretrained": str(weights), "epochs": 40})
    assert seen["train"]["pretrained"] == str(weights) and seen["train"]["epochs"] == 40
    assert seen["train"]["backbone"] == "resnet101"  # the rest of the preset stays
    assert bm.PRESETS["paper-sim"].train.get("pretrained") is None  # the preset itself is not changed


def test_bad_set_overrides_are_refused_before_anything_is_written(tmp_path, capsys):
    for args, message in ((["--set", "bogus=3"], "training.bogus: unknown key"),
                          (["--set", "epochs"], "expected KEY=VALUE"),
                          (["--set", f"pretrained={tmp_path / 'missing.pt'}"], "no such file"),
                          (["--set", "lr=-1"], "training.lr")):
        assert cell_main(["benchmark", "--preset", "smoke", "--out", str(tmp_path / "o"), *args]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_an_out_directory_no_benchmark_made_is_refused_untouched(tmp_path, capsys):
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "report.md").write_text("my notes")
    assert cell_main(["benchmark", "--preset", "smoke", "--out", str(theirs)]) == 2
    err = capsys.readouterr().err.strip()
    assert "no benchmark made it" in err and len(err.splitlines()) == 1
    assert [p.name for p in theirs.iterdir()] == ["report.md"] and (theirs / "report.md").read_text() == "my notes"
