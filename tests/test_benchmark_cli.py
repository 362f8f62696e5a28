"""`cell benchmark --set`: training overrides for every model of a preset, checked before anything runs."""

import pytest

import cell.benchmark as bm
from cell.cli import main as cell_main


def test_set_overrides_reach_every_model_and_bad_ones_are_refused(tmp_path, monkeypatch, capsys):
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
    for args, message in ((["--set", "bogus=3"], "training.bogus: unknown key"),
                          (["--set", "epochs"], "expected KEY=VALUE"),
                          (["--set", f"pretrained={tmp_path / 'missing.pt'}"], "no such file"),
                          (["--set", "lr=-1"], "training.lr")):
        assert cell_main(["benchmark", "--preset", "smoke", "--out", str(tmp_path / "o"), *args]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything was written
