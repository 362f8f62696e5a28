"""`cell camera check` on a RealSense recording made in the test."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

pytest.importorskip("pyrealsense2")

from cell.cli.main import main  # noqa: E402
from conftest import ROOT  # noqa: E402
from test_realsense import CH, COLOR_COEFFS, COLOR_K, CW, color_img, make_recording  # noqa: E402


def write_config(tmp_path, **camera) -> str:
    data = yaml.safe_load((ROOT / "config/sim.yaml").read_text())
    data["camera"] = {"kind": "realsense", "width": CW, "height": CH, "T_base_cam": data["camera"]["T_base_cam"],
                      **camera}
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_check_writes_a_frame_of_the_camera_it_prints(tmp_path, capsys):
    rec = make_recording(tmp_path / "bringup.db3", n=3)
    out = tmp_path / "out"
    assert main(["camera", "check", "--config", write_config(tmp_path, recording=str(rec)), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for line in ("serial SW-D4XX-1", "resolution: 96 x 72", "frame rate: 30 fps", "depth scale: 0.0001 m per unit",
                 "fx 80.000, fy 82.000, ppx 47.300, ppy 35.800, model brown_conrady", "holes: "):
        assert line in text, line
    depth = np.load(out / "depth.npy")
    assert depth.dtype == np.float32 and depth.shape == (CH, CW)
    holes = float(text.split("holes: ")[1].split("%")[0]) / 100
    assert np.isnan(depth).mean() == pytest.approx(holes, abs=0.001) and 0.05 < holes < 0.4
    assert np.nanmax(depth) == pytest.approx(0.9, abs=1e-6)  # frame 0's floor
    rgb = cv2.cvtColor(cv2.imread(str(out / "rgb.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(rgb, color_img(0))
    intr = json.loads((out / "intrinsics.json").read_text())
    assert set(intr) == {"width", "height", "fx", "fy", "ppx", "ppy", "model", "coeffs"}
    assert (intr["width"], intr["height"], intr["fx"], intr["ppx"]) == (CW, CH, COLOR_K["fx"], COLOR_K["ppx"])
    assert intr["coeffs"] == COLOR_COEFFS


def test_check_reports_a_bad_recording_without_a_traceback(tmp_path, capsys):
    bad = tmp_path / "broken.db3"
    bad.write_bytes(b"\0" * 4096)
    assert main(["camera", "check", "--config", write_config(tmp_path, recording=str(bad))]) == 1
    err = capsys.readouterr().err
    assert "broken.db3" in err and "cannot be played" in err and "Traceback" not in err


def test_check_reports_a_bad_filter_as_a_config_error(tmp_path, capsys):
    rec = make_recording(tmp_path / "r.db3", n=1)
    cfg = write_config(tmp_path, recording=str(rec), filters={"spatial": {"nope": 1.0}})
    assert main(["camera", "check", "--config", cfg]) == 2
    assert "camera.filters.spatial.nope" in capsys.readouterr().err
