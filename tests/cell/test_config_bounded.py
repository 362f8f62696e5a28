"""Every YAML the product reads goes through the one bounded reader, and numbers are numbers (issue 22,
items 12 and 17).

- item libraries (`sim.items`) and training settings files were read with a bare `yaml.safe_load`:
  `/dev/zero` grew `check-config` to 24 GB, an alias bomb hung it, `/dev/urandom` died with SIGSEGV. Each is
  now a one-line error, at once, in bounded memory: the children run under a 2 GiB address-space limit, so a
  regression fails here instead of taking the machine with it;
- `retrain.every: true` was 1 and `every: 1:30` was 90 (YAML 1.1's base 60); a config error took two lines.
"""

from __future__ import annotations

import copy
import math
import os
import resource
import subprocess
import sys

import pytest

from cell.cli.main import main
from cell.config import ConfigError, load_config
from conftest import ROOT, sim_dict, write_config
from settings.yaml_read import parse_yaml, read_yaml
from test_config_hostile import BILLION_LAUGHS

MEMORY_LIMIT = 2 << 30  # 2 GiB of address space: torch and MuJoCo fit, a file read to its end does not


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_bounded(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """A child python under the memory limit; a hang is a failure, not a stuck suite."""
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, cwd=ROOT,
                          preexec_fn=_limit_memory, timeout=timeout, env={**os.environ, "PYTHONPATH": str(ROOT)})


def one_line(res: subprocess.CompletedProcess, status: int = 2) -> str:
    assert res.returncode == status, (res.returncode, res.stderr[-2000:])
    err = res.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def config_with_items(tmp_path, items_file) -> str:
    d = sim_dict()
    d["cell"]["data_dir"] = str(tmp_path / "data")
    d["sim"]["items"] = [str(items_file)]
    return str(write_config(tmp_path, d))


# ------------------------------------------------------------------- item 12: hostile item libraries
ITEMS_SNIPPET = """
import sys
from sim_drivers.items import ItemLibraryError, load_library
try:
    load_library(sys.argv[1:])
except ItemLibraryError as exc:
    sys.exit(f"refused: {exc}")
print("read")
"""


def hostile_file(tmp_path, kind: str, key: str = "items") -> str:
    if kind.startswith("/dev/"):
        return kind
    path = tmp_path / f"{kind}.yaml"
    if kind == "bomb":
        path.write_text(BILLION_LAUGHS.replace("cell: {id: *i, data_dir: data}", f"{key}: *i"))
    elif kind == "fifo":
        os.mkfifo(path)  # nothing ever writes to it: a reader that opens it waits for good
    elif kind == "noise":
        path.write_bytes(os.urandom(256 << 10))
    return str(path)


@pytest.mark.parametrize("kind, expect", [
    ("/dev/zero", "cannot read a device as an item library file (only regular files are read)"),
    ("/dev/urandom", "cannot read a device as an item library file (only regular files are read)"),
    ("bomb", "not valid YAML at line 1, column 4: anchors (&a) are not allowed in a config"),
    ("noise", "not a text item library file"),
    ("fifo", "cannot read a FIFO as an item library file (only regular files are read)"),
])
def test_hostile_item_libraries_are_one_line_at_once(tmp_path, kind, expect):
    """The item library loader (sim.items) in a child under the memory limit: before, /dev/zero and the bomb
    ran into it (MemoryError, a traceback), /dev/urandom died of a signal, the FIFO blocked until the timeout."""
    path = hostile_file(tmp_path, kind)
    err = one_line(run_bounded("-c", ITEMS_SNIPPET, path, timeout=60), status=1)
    assert err.startswith(f"refused: {path}: {expect}"), err


@pytest.mark.parametrize("kind", ["fifo", "noise"])
def test_check_config_names_a_hostile_item_library(tmp_path, capsys, kind):
    """End to end: check-config's preflight loads sim.items and says which file is wrong, on one line of its
    list (the FIFO used to hang it for good)."""
    path = hostile_file(tmp_path, kind)
    res = subprocess.run([sys.executable, "-m", "cell.cli", "check-config", config_with_items(tmp_path, path)],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
    lines = res.stderr.splitlines()
    assert len(lines) == 2 and lines[1].startswith(f"  sim.items: {path}: "), res.stderr


def test_a_fifo_as_the_config_itself(tmp_path):
    path = hostile_file(tmp_path, "fifo")
    err = one_line(run_bounded("-m", "cell.cli", "check-config", path, timeout=60))
    assert err == f"cell: {path}: cannot read a FIFO as a config file (only regular files are read)"


TRAIN_SNIPPET = """
import sys
from model.config import ConfigError, load_train_config
try:
    load_train_config(sys.argv[1])
except ConfigError as exc:
    sys.exit(f"refused: {exc}")
print("read")
"""


@pytest.mark.parametrize("kind", ["/dev/zero", "bomb", "fifo", "noise"])
def test_training_settings_files_are_read_bounded(tmp_path, kind):
    """model.config.load_train_config (`python -m model.train --config FILE`) read YAML with a bare safe_load."""
    path = hostile_file(tmp_path, kind, key="training")
    err = one_line(run_bounded("-c", TRAIN_SNIPPET, path, timeout=60), status=1)
    assert err.startswith(f"refused: {path}: "), err


def test_the_item_libraries_are_read_by_the_bounded_reader():
    for path in (ROOT / "config" / "items").glob("*.yaml"):
        assert read_yaml(path, "item library file")["items"]


# ------------------------------------------------------------------- item 17: numbers are numbers
def cfg_file(tmp_path, text: str):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    return path


def sim_text(tmp_path, old: str, new: str) -> str:
    text = (ROOT / "config" / "sim.yaml").read_text().replace("data_dir: data/sim", f"data_dir: {tmp_path / 'data'}")
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize("value, got", [("true", "a boolean (got True)"), ("1:30", "a string (got '1:30')"),
                                        ('"500"', "a string (got '500')")])
def test_retrain_every_takes_a_number_only(tmp_path, capsys, value, got):
    path = cfg_file(tmp_path, sim_text(tmp_path, "every: 500", f"every: {value}"))
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err == f"cell: {path}: retrain.every: must be a number, not {got}\n"


@pytest.mark.parametrize("old, new, field", [
    ("epochs: 10", "epochs: true", "training.epochs"),  # the training section inside a cell config
    ("max_speed: 1.0", "max_speed: false", "safety.max_speed"),
    ("size: [0.30, 0.34, 0.12]", "size: [0.30, true, 0.12]", "bins.pick.size.1"),
    ("fx: 135.0", "fx: '135'", "camera.intrinsics.fx"),
])
def test_a_boolean_or_a_string_is_no_number_anywhere(tmp_path, old, new, field):
    with pytest.raises(ConfigError) as err:
        load_config(cfg_file(tmp_path, sim_text(tmp_path, old, new)))
    assert str(err.value).startswith(f"{tmp_path / 'c.yaml'}: {field}: must be a number, not a ")
    assert "\n" not in str(err.value)


def test_yaml_1_2_scalars():
    doc = parse_yaml("a: 1:30\nb: 0777\nc: 1e-3\nd: 2026-12-22\ne: yes\nf: .inf\ng: 0x1F\nh: ~\ni: True\n"
                     "j: -.5\nk: 0o17\nl: off\n", "<test>")
    assert doc == {"a": "1:30", "b": 777, "c": 0.001, "d": "2026-12-22", "e": "yes", "f": math.inf, "g": 31,
                   "h": None, "i": True, "j": -0.5, "k": 15, "l": "off"}
    assert all(type(doc[k]) is int for k in "bgk") and type(doc["c"]) is float


def test_a_schema_error_is_one_line(tmp_path, capsys):
    path = cfg_file(tmp_path, sim_text(tmp_path, "max_speed: 1.0", "max_speed: -1.0"))
    assert main(["check-config", str(path)]) == 2
    assert capsys.readouterr().err == f"cell: {path}: safety.max_speed: Input should be greater than 0 (got -1.0)\n"


def test_several_schema_errors_are_one_line_each(tmp_path, capsys):
    d = copy.deepcopy(sim_dict())
    d["cell"]["data_dir"] = str(tmp_path / "data")
    d["retrain"]["every"] = True
    d["safety"]["bogus"] = 1
    path = write_config(tmp_path, d)
    assert main(["check-config", str(path)]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines == [f"cell: {path}: safety.bogus: unknown key",
                     f"{path}: retrain.every: must be a number, not a boolean (got True)"]


def test_every_shipped_config_still_loads():
    for path in sorted((ROOT / "config").glob("*.yaml")):
        assert load_config(path).cell.id
