"""`cell camera check` on a replayed store and on the simulated camera."""

from __future__ import annotations

import json

import numpy as np
import yaml

from cell.cli.main import main
from conftest import ROOT
from store import Store
from test_replay import H, W, images, intr


def test_check_a_replayed_store(tmp_path, capsys):
    root = tmp_path / "store"
    with Store.open(root, cell_id="cell-r") as store:
        store.append({"episode": 0, "bin": "A", "intrinsics": intr(0), "T_base_cam": np.eye(4), "y": 1,
                      "reason": "vacuum_seal"}, *images(0))
    data = yaml.safe_load((ROOT / "config/sim.yaml").read_text())
    data["camera"].update(kind="replay", recording=str(root))
    data["camera"].pop("intrinsics")  # a replay camera's come with each recorded frame
    cfg = tmp_path / "replay.yaml"
    cfg.write_text(yaml.safe_dump(data))
    assert main(["camera", "check", "--config", str(cfg), "--out", str(tmp_path / "out")]) == 0
    text = capsys.readouterr().out
    assert "serial replay:cell-r" in text and f"resolution: {W} x {H}" in text
    assert f"holes: {1 / H:.1%}" in text  # one row of NaN
    np.testing.assert_array_equal(np.load(tmp_path / "out/depth.npy"), images(0)[1])
    assert json.loads((tmp_path / "out/intrinsics.json").read_text()) == intr(0).to_dict()


def test_check_the_simulated_camera(tmp_path, capsys):
    assert main(["camera", "check", "--config", str(ROOT / "config/sim.yaml"), "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "camera: sim (simulated)" in text and "resolution: 128 x 128" in text and "fx 135.000" in text
    depth = np.load(tmp_path / "depth.npy")
    assert depth.shape == (128, 128) and np.nanmin(depth) > 0.3
