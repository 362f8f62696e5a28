"""The item library: the shipped sets, validation messages, and mesh items in the world."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ROOT
from sim_drivers.items import ItemLibraryError, load_library, load_library_file, sample_items

CONSUMER = ROOT / "config/items/consumer.yaml"
ADVERSARIAL = ROOT / "config/items/adversarial.yaml"


def _share(types, optical: str) -> float:
    w = np.array([t.weight for t in types])
    return float(w[[t.optical == optical for t in types]].sum() / w.sum())


def test_shipped_sets_are_like_the_papers():
    consumer, adversarial = load_library_file(CONSUMER), load_library_file(ADVERSARIAL)
    assert {"box", "bottle", "cylinder", "clamshell", "ellipsoid"} <= {t.shape for t in consumer}
    assert _share(consumer, "diffuse") > 0.7
    assert any(t.suction.leak > 0 for t in consumer)  # porous pouches
    for optical in ("transparent", "mirror", "shiny"):
        assert _share(adversarial, optical) > 0.1
    assert _share(adversarial, "diffuse") == 0.0


def _write(tmp_path: Path, items) -> Path:
    p = tmp_path / "lib.yaml"
    p.write_text(yaml.safe_dump({"items": items}))
    return p


GOOD = {"name": "box", "shape": "box", "size": [0.1, 0.08, [0.03, 0.05]], "mass": 0.2, "colours": [[1, 0, 0]]}


@pytest.mark.parametrize("change, expect", [
    ({"size": None}, "items.0: Value error, shape 'box' needs size"),
    ({"optical": "glossy"}, "items.0.optical"),
    ({"mass": [0.5, 0.2]}, "items.0.mass: range must be [lo, hi] with lo <= hi"),
    ({"colours": [[2, 0, 0]]}, "items.0.colours: colour components must be in 0..1"),
    ({"radius": 0.03}, "does not take radius"),
    ({"suction": {"seal_prob": 0.9, "porous": True}}, "items.0.suction.porous: unknown key"),
])
def test_a_bad_library_is_named_by_file_with_its_field(tmp_path, change, expect):
    item = {**GOOD, **change}
    item = {k: v for k, v in item.items() if v is not None}
    path = _write(tmp_path, [item])
    with pytest.raises(ItemLibraryError) as err:
        load_library_file(path)
    msg = str(err.value).replace("Value error, ", "")
    assert str(path) in msg and expect.replace("Value error, ", "") in msg


def test_a_repeated_item_name_is_refused(tmp_path):
    with pytest.raises(ItemLibraryError, match="repeated: box"):
        load_library_file(_write(tmp_path, [GOOD, copy.deepcopy(GOOD)]))  # one object twice is written as an alias


def test_a_missing_library_or_mesh_file_is_named(tmp_path):
    with pytest.raises(ItemLibraryError, match="no such item library file"):
        load_library([tmp_path / "nope.yaml"])
    mesh_item = {k: v for k, v in GOOD.items() if k != "size"} | {"shape": "mesh", "mesh": "x.obj"}
    with pytest.raises(ItemLibraryError, match="items.0.mesh: no such mesh file"):
        load_library_file(_write(tmp_path, [mesh_item]))


def test_sampling_is_seeded():
    types = load_library([CONSUMER])
    a = sample_items(types, 30, np.random.default_rng(5))
    b = sample_items(types, 30, np.random.default_rng(5))
    assert [(i.name, i.mass, i.extents) for i in a] == [(i.name, i.mass, i.extents) for i in b]


def test_sampled_masses_are_within_their_ranges():
    for it in sample_items(load_library([CONSUMER]), 30, np.random.default_rng(5)):
        lo, hi = it.type.mass
        assert lo <= it.mass <= hi


OCTAHEDRON = """v 0.04 0 0
v -0.04 0 0
v 0 0.03 0
v 0 -0.03 0
v 0 0 0.02
v 0 0 -0.02
f 1 3 5
f 3 2 5
f 2 4 5
f 4 1 5
f 3 1 6
f 2 3 6
f 4 2 6
f 1 4 6
"""


def test_mesh_items_drop_into_the_bin(tmp_path):
    from cell.config import load_config
    from sim_drivers.build import bin_world

    (tmp_path / "gem.obj").write_text(OCTAHEDRON)
    lib = _write(tmp_path, [{"name": "gem", "shape": "mesh", "mesh": "gem.obj", "scale": [0.9, 1.2],
                             "mass": 0.1, "colours": [[0.2, 0.8, 0.2]]}])
    cfg = load_config(ROOT / "config/sim.yaml", {"sim.items": [str(lib)]})
    w = bin_world(cfg)
    w.reset("A", seed=1, n=4)
    assert len(w.items_in_bin("A")) == 4
    assert all(0.015 < max(it.extents) < 0.06 for it in w.items)
