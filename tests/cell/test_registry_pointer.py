"""current.json is read as untrusted (issue 22, item 9): a pointer to a model outside the registry was
hot-loaded (weights-only loading stopped the malicious pickle; it still is the only loader), and a corrupt
pointer (a list, `{"model": 5}`, binary bytes) made `cell run` exit 2 "refuses this configuration:
AttributeError", though the config was fine. Now a pointer is used only if its model resolves inside the
registry; anything else is one line naming the file and what is wrong, and the cell runs without a model."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

from conftest import ROOT, instant_dict, write_config
from model.inference import NoModel, resolve_model_path
from model.registry import Registry, RegistryError
from store import Store

CORRUPT = {
    "list": (b'["v0001/model.pt"]', "holds a JSON list, not an object naming a model"),
    "model_5": (b'{"version": "v0001", "model": 5}', "`model` must be a path inside"),
    "binary": (bytes(range(256)), "not a JSON pointer to a model"),
    "half_written": (b'{"version": "v0001", "mod', "not a JSON pointer to a model"),
    "metrics_list": (b'{"version": "v0001", "model": "v0001/model.pt", "metrics": [1]}', "`metrics` must be an object"),
}


@pytest.fixture
def registry(tmp_path):
    root = tmp_path / "data" / "registry"
    (root / "v0001").mkdir(parents=True)
    (root / "v0001" / "model.pt").write_bytes(b"weights")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "model.pt").write_bytes(b"not ours")
    return root


def point(root, model) -> None:
    (root / "current.json").write_text(json.dumps({"version": "v0001", "model": model, "metrics": {}}))


def test_a_pointer_inside_the_registry_is_used(registry):
    point(registry, "v0001/model.pt")
    assert Registry(registry).current()["path"] == str((registry / "v0001" / "model.pt").resolve())


@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_a_pointer_outside_the_registry_is_refused(registry, how):
    outside = registry.parents[1] / "outside" / "model.pt"
    if how == "absolute":
        model = str(outside)
    elif how == "dotdot":
        model = "../../outside/model.pt"
    else:  # a link inside the registry that leads out of it
        (registry / "v0002").symlink_to(outside.parent)
        model = "v0002/model.pt"
    point(registry, model)
    for read in (Registry(registry).current, Registry(registry).poll_current):
        with pytest.raises(RegistryError) as err:
            read()
        msg = str(err.value)
        assert msg.startswith(f"{registry / 'current.json'}: `model` {model!r} resolves to {outside}")
        assert "outside the registry" in msg and "\n" not in msg
    with pytest.raises(NoModel, match="outside the registry"):  # what `cell model`/`cell poke` load through
        resolve_model_path(registry)


@pytest.mark.parametrize("case", sorted(CORRUPT))
def test_a_corrupt_pointer_is_one_line_naming_it(registry, case):
    raw, expect = CORRUPT[case]
    (registry / "current.json").write_bytes(raw)
    with pytest.raises(RegistryError) as err:
        Registry(registry).poll_current()
    assert str(err.value).startswith(f"{registry / 'current.json'}: {expect}") and "\n" not in str(err.value)


def test_a_fifo_as_the_pointer_does_not_hang(registry):
    os.mkfifo(registry / "current.json")  # nothing writes to it: an open() for reading waits for good
    said = []

    def read():
        try:
            Registry(registry).current()
        except RegistryError as exc:
            said.append(str(exc))

    t = threading.Thread(target=read, daemon=True)  # a regression hangs the thread, not the suite
    t.start()
    t.join(60)
    assert said and "not a regular file" in said[0], said


@pytest.mark.parametrize("case", ["list", "model_5", "binary", "outside"])
def test_cell_run_on_an_unusable_model_pointer_runs_without_a_model(tmp_path, registry, case):
    data = registry.parent
    Store.open(data, cell_id="sim-cell-1").close()
    if case == "outside":
        point(registry, str(tmp_path / "outside" / "model.pt"))
        expect = "outside the registry"
    else:
        (registry / "current.json").write_bytes(CORRUPT[case][0])
        expect = CORRUPT[case][1]
    cfg = write_config(tmp_path, instant_dict(data))
    res = subprocess.run([sys.executable, "-m", "cell.cli", "run", "--config", str(cfg), "--max-picks", "2"],
                         capture_output=True, text=True, cwd=ROOT, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Traceback" not in res.stderr and "refuses this configuration" not in res.stderr
    warnings = [line for line in res.stderr.splitlines() if "current.json" in line]
    assert len(warnings) == 1, res.stderr[-3000:]
    assert warnings[0].startswith(f"cell: warning: {registry / 'current.json'}: ") and expect in warnings[0]
    assert warnings[0].endswith("; running without a model")
    events = [json.loads(line)["event"] for line in (data / "logs" / "cell.jsonl").read_text().splitlines()]
    assert "model_pointer_unusable" in events and "model_loaded" not in events and "model_load_failed" not in events
    with Store.open(data, readonly=True) as s:
        assert len(s) == 2  # it ran


@pytest.mark.parametrize("case", ["list", "binary"])
def test_registering_replaces_an_unusable_pointer(tmp_path, registry, case):
    """A trainer finishing against a corrupt pointer registers its model and points at it (it used to crash
    on the pointer after the whole training run)."""
    (registry / "current.json").write_bytes(CORRUPT[case][0])
    model = tmp_path / "new.pt"
    model.write_bytes(b"weights")
    meta = Registry(registry).register(model, {}, {"val_rmse_mm": 5.0}, [])
    assert meta["promoted"] and CORRUPT[case][1] in meta["reason"]
    assert Registry(registry).current()["version"] == meta["version"]
