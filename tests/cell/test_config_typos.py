"""A typo anywhere in a config is refused (issue 11): every key of the shipped configs, nested ones included,
misspelt in turn, makes `cell check-config` exit 2 with the misspelt key's dotted path in the message.

The keys walked are those of each file as the schema reads it (`Config.model_dump`): the file's own and
every field left at its default, so the sensor model's parameters (`camera.sensor.*`) are walked for the
sim camera; the RealSense file also gets every librealsense filter option (`camera.filters.*.*`). A
misspelt key fails the schema before check-config's preflight builds anything, so all of them go through
the CLI's own entry point, and one through a real `python -m cell.cli` process.
"""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest

from cell.cli.main import main
from cell.config import load_config
from conftest import ROOT, write_config
from drivers.config import RealSenseFilters
from test_config_hostile import problem_lines


def full(name: str) -> dict:
    """A shipped config with every field written out (defaults included), as a person could write it."""
    d = load_config(ROOT / "config" / name).model_dump(mode="json")
    if d["camera"]["kind"] == "realsense":  # every filter, every option (a value in every option's range)
        d["camera"]["filters"] = {filt: dict.fromkeys(f.annotation.__args__[0].model_fields, 1.0)
                                  for filt, f in RealSenseFilters.model_fields.items()}
    return d


BASES = {name: full(name) for name in ("sim.yaml", "ur5e_realsense.yaml")}


def key_paths(node, prefix: tuple = ()):
    if isinstance(node, dict):
        for key, value in node.items():
            yield (*prefix, key)
            yield from key_paths(value, (*prefix, key))


def misspelt(d: dict, path: tuple) -> tuple[dict, str]:
    """`d` with the key at `path` misspelt (its last letter doubled, in place), and the misspelt dotted path."""
    d = copy.deepcopy(d)
    node = d
    for key in path[:-1]:
        node = node[key]
    wrong = path[-1] + path[-1][-1]
    items = [(wrong if k == path[-1] else k, v) for k, v in node.items()]
    node.clear()
    node.update(items)
    return d, ".".join((*path[:-1], wrong))


CASES = [(name, path) for name, base in BASES.items() for path in key_paths(base)]


@pytest.fixture(autouse=True)
def _at_root(monkeypatch):
    monkeypatch.chdir(ROOT)  # the shipped configs name their item libraries relative to the checkout


def test_the_full_configs_are_valid(tmp_path):
    for name, d in BASES.items():
        assert load_config(write_config(tmp_path, d, name)).camera.kind == d["camera"]["kind"]
    assert len(CASES) > 250  # the walk reaches the nested sections (the sensor model, the filters, training)
    for field in ("camera.sensor.baseline", "camera.filters.spatial.filter_smooth_alpha", "camera.intrinsics.fx",
                  "training.lr", "retrain.every", "safety.workspace.min", "bins.pick.pose.xyz"):
        assert any(".".join(p) == field for _, p in CASES), field


@pytest.mark.parametrize("name, path", CASES, ids=[f"{n.removesuffix('.yaml')}:{'.'.join(p)}" for n, p in CASES])
def test_a_misspelt_key_is_refused_by_its_dotted_path(tmp_path, capsys, name, path):
    d, wrong = misspelt(BASES[name], path)
    rc = main(["check-config", str(write_config(tmp_path, d))])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and "Traceback" not in err
    problems = problem_lines(err)
    assert any(wrong in line for line in problems), err


def test_the_issue_example_through_a_real_process(tmp_path):
    d = copy.deepcopy(BASES["sim.yaml"])
    d["camera"]["sensor"] = {"basline": 0.05}
    res = subprocess.run([sys.executable, "-m", "cell.cli", "check-config", str(write_config(tmp_path, d))],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "camera.sensor.basline: unknown key" in res.stderr
