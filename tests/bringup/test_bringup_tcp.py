"""`cell calibrate tcp` against the simulated cell whose tool is not the length robot.tool_offset says
(sim.tool_length): the fitted effective z is the truth (the cup's compression included), written back it
makes touches land on the floor, and a floor with things on it is refused. The fit itself on a tilted plane."""

import re
from pathlib import Path

import numpy as np
import pytest

from cell.bringup.session import fit_plane
from cell.cli.main import main
from cell.config import load_config
from conftest import ROOT
from settings.yaml_edit import edited_text

TRUE_LENGTH = 0.153  # m: the simulated tool, 3 mm longer than the config's 0.15
COMPRESSION = 0.004  # the config's gripper.compression: the force stop squeezes the cup this much


def derived(tmp_path: Path, updates: dict) -> Path:
    text = edited_text((ROOT / "config" / "sim.yaml").read_text(), {"cell.data_dir": str(tmp_path / "data"), **updates})
    path = tmp_path / "sim.yaml"
    path.write_text(text)
    return path


def _number(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in:\n{text}"
    return float(m.group(1))


def test_labels_with_the_fitted_tool_land_on_the_floor(tmp_path, capsys):
    path = derived(tmp_path, {"sim.tool_length": TRUE_LENGTH})
    assert main(["calibrate", "tcp", "--config", str(path), "--yes"]) == 0
    out = capsys.readouterr().out
    # Before: with the configured tool every touch reads the floor 1 mm low (3 mm longer, 4 mm squeezed).
    assert _number(r"floor seen with robot.tool_offset: height ([-+.\d]+) m", out) == pytest.approx(-0.001, abs=1e-4)
    assert _number(r"fit residual: rms ([.\d]+) mm", out) < 0.05
    assert _number(r"floor tilt ([.\d]+) deg", out) < 0.01
    z = load_config(path).robot.tool_offset[2]
    assert z == pytest.approx(TRUE_LENGTH - COMPRESSION, abs=5e-4)  # the brief's bound; in fact:
    assert z == pytest.approx(TRUE_LENGTH - COMPRESSION, abs=2e-5)
    assert "# suction tool: 150 mm along the flange z axis" in path.read_text()  # the comment stays
    # After: the same touches, fitting the floor with the written tool, find it where it is (nothing written:
    # no terminal to confirm on and no --yes).
    assert main(["calibrate", "tcp", "--config", str(path), "--solve", "floor"]) == 0
    out = capsys.readouterr().out
    assert _number(r"floor: height ([-+.\d]+) m", out) == pytest.approx(0.0, abs=5e-5)
    assert "not written" in out


def test_a_floor_with_items_on_it_is_refused_with_nothing_written(tmp_path, capsys):
    path = derived(tmp_path, {"sim.tool_length": TRUE_LENGTH})
    before = path.read_text()
    assert main(["calibrate", "tcp", "--config", str(path), "--bin", "pick", "--yes"]) == 1  # the pile is in pick
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "off the fitted plane" in err[0] and "Nothing written" in err[0], err
    assert path.read_text() == before


def test_the_fit_recovers_the_tool_error_over_a_tilted_floor():
    rng = np.random.default_rng(3)
    centre = np.array([0.45, 0.2])
    xy = centre + rng.uniform(-0.12, 0.12, (12, 2))
    slope = np.array([np.tan(np.radians(0.5)), -np.tan(np.radians(0.2))])
    floor, dz = 0.01, 0.0021  # the tool is 2.1 mm longer than configured: the FK contacts read 2.1 mm high
    true_z = floor + (xy - centre) @ slope
    axes = np.tile([0.0, 0.0, -1.0], (12, 1))
    pts = np.column_stack([xy, true_z + dz + rng.normal(0, 2e-5, 12)])
    fit = fit_plane(pts, centre, axes, floor)
    assert fit.tool_dz == pytest.approx(dz, abs=5e-5)
    assert fit.slope == pytest.approx(slope, abs=1e-3)
    assert fit.tilt_deg == pytest.approx(np.degrees(np.arctan(np.hypot(*slope))), abs=0.02)
    assert fit.rms < 5e-5
    seen = fit_plane(pts, centre)  # the configured tool's view: the floor 2.1 mm high, same tilt
    assert seen.height == pytest.approx(floor + dz, abs=5e-5) and seen.tool_dz == 0.0
