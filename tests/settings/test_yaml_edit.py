"""What bring-up commands write into a cell's YAML (settings/yaml_edit.py through cell.config.write_config):
the integrator's comments and layout survive, the diff is shown, nothing is written without a yes, a change
that would make the config invalid is refused, and the previous text is kept. And `cell init`."""

import os
import shutil
import subprocess
import sys

import pytest
import yaml

from cell.config import ConfigError, load_config, write_config
from conftest import ROOT

CELL = [sys.executable, "-m", "cell.cli"]


@pytest.fixture
def cell_yaml(tmp_path):
    path = tmp_path / "my_cell.yaml"
    shutil.copy(ROOT / "config" / "ur5e_realsense.yaml", path)
    return path


def test_an_update_changes_only_its_values(cell_yaml):
    before = cell_yaml.read_text()
    said = []
    pose = {"xyz": [0.4512345678, 0.0123, 1.04], "rpy": [3.13, 0.01, -0.02]}
    assert write_config(cell_yaml, {"camera.T_base_cam": pose, "gripper.seal_wait_s": 0.3}, yes=True, out=said.append)
    after = cell_yaml.read_text()
    comments = [line.split("#", 1)[1] for line in before.splitlines() if "#" in line]
    assert all(c in after for c in comments)  # every comment is still there
    changed = [(a, b) for a, b in zip(before.splitlines(), after.splitlines()) if a != b]
    assert len(before.splitlines()) == len(after.splitlines()) and len(changed) == 2, changed
    assert "T_base_cam: {xyz: [0.451235, 0.0123, 1.04], rpy: [3.13, 0.01, -0.02]}" in changed[0][1]
    assert changed[1][1].split("#")[0].strip() == "seal_wait_s: 0.3"
    assert changed[1][1].index("#") == changed[1][0].index("#")  # the comment stays in its column
    cfg = load_config(cell_yaml)
    assert cfg.gripper.seal_wait_s == 0.3 and cfg.camera.T_base_cam.xyz[0] == pytest.approx(0.451235)
    assert (cell_yaml.parent / "my_cell.yaml.bak").read_text() == before
    diff = "\n".join(said)
    assert "-  seal_wait_s: 0.35" in diff and "+  seal_wait_s: 0.3" in diff


def test_nothing_is_written_without_a_yes(cell_yaml):
    before = cell_yaml.read_text()
    said = []
    assert not write_config(cell_yaml, {"gripper.seal_wait_s": 0.3}, out=said.append, interactive=False)
    assert "pass --yes" in said[-1] and "+  seal_wait_s: 0.3" in said[0]
    assert not write_config(cell_yaml, {"gripper.seal_wait_s": 0.3}, out=said.append, interactive=True, ask=lambda q: "n")
    assert cell_yaml.read_text() == before and not (cell_yaml.parent / "my_cell.yaml.bak").exists()
    assert write_config(cell_yaml, {"gripper.seal_wait_s": 0.3}, out=said.append, interactive=True, ask=lambda q: "y")
    assert load_config(cell_yaml).gripper.seal_wait_s == 0.3


def test_a_change_that_makes_the_config_invalid_is_never_written(cell_yaml):
    before = cell_yaml.read_text()
    with pytest.raises(ConfigError, match="gripper.seal_wait_s"):
        write_config(cell_yaml, {"gripper.seal_wait_s": -1.0}, yes=True, out=lambda s: None)
    with pytest.raises(ConfigError, match="gripper.seal_wiat_s: unknown key"):
        write_config(cell_yaml, {"gripper.seal_wiat_s": 0.3}, yes=True, out=lambda s: None)
    with pytest.raises(ValueError, match="non-finite"):
        write_config(cell_yaml, {"gripper.seal_wait_s": float("nan")}, yes=True, out=lambda s: None)
    assert cell_yaml.read_text() == before
    assert sorted(p.name for p in cell_yaml.parent.iterdir()) == ["my_cell.yaml"]  # no temp files left behind


def test_cell_init_writes_a_loadable_template_only_where_none_is(tmp_path):
    path = tmp_path / "cells" / "new.yaml"
    run = subprocess.run(CELL + ["init", "--config", str(path), "--host", "10.0.0.7", "--id", "cell-07",
                                 "--data-dir", str(tmp_path / "data")], capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    cfg = load_config(path)
    assert (cfg.arm.host, cfg.cell.id, cfg.arm.kind, cfg.camera.kind) == ("10.0.0.7", "cell-07", "ur", "realsense")
    assert "# the UR controller's address" in path.read_text()  # the template's documentation came along
    text = path.read_text()
    again = subprocess.run(CELL + ["init", "--config", str(path)], capture_output=True, text=True, cwd=ROOT)
    assert again.returncode == 2 and "already exists" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert path.read_text() == text
    forced = subprocess.run(CELL + ["init", "--config", str(path), "--template", "sim", "--force"], capture_output=True,
                            text=True, cwd=ROOT)
    assert forced.returncode == 0, forced.stderr
    assert load_config(path).arm.kind == "sim" and (path.parent / "new.yaml.bak").read_text() == text
    assert yaml.safe_load(path.read_text())["cell"]["id"] == "sim-cell-1"


@pytest.mark.parametrize("name", ["sim.yaml", "sim_ur.yaml", "ur5e_realsense.yaml"])
def test_the_shipped_configs_come_back_byte_for_byte(name):
    from settings.yaml_edit import edited_text
    text = (ROOT / "config" / name).read_text()
    assert edited_text(text, {}) == text


def test_a_file_in_its_own_block_style_keeps_it(tmp_path):
    from settings.yaml_edit import edited_text
    text = ("policy:\n    kind: random   # the paper's\n    seed: 0\nsim:\n    items:\n    - config/items/consumer.yaml\n"
            "    n_items:\n    - 10\n    - 16\n")
    out = edited_text(text, {"policy.seed": 3})
    assert out == text.replace("seed: 0", "seed: 3")


# ------------------------------------------------------------- issue 22, item 3: two editors at once
EDITOR = """
import sys
from cell.config import write_config
write_config(sys.argv[1], {sys.argv[2]: float(sys.argv[3])}, yes=True, out=lambda s: None)
"""


def other_editor(path, dotted: str, value: float) -> None:
    """A second process writing the same file through the editor (another bring-up command)."""
    subprocess.run([sys.executable, "-c", EDITOR, str(path), dotted, str(value)], cwd=ROOT, check=True, timeout=120,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_a_change_written_while_the_operator_reads_the_diff_is_not_overwritten(cell_yaml):
    """Before, the editor replaced the file with the text it had read plus its own change: the other
    editor's change (written while this one waited for its yes) was lost without a word."""
    from cell.errors import UserError

    def ask(question):
        other_editor(cell_yaml, "gripper.seal_wait_s", 0.3)  # lands between this editor's read and its replace
        return "y"

    theirs = cell_yaml.read_text()
    with pytest.raises(UserError) as err:
        write_config(cell_yaml, {"descent.speed": 0.02}, interactive=True, ask=ask, out=lambda s: None)
    assert str(err.value) == f"{cell_yaml} changed on disk since it was read: run again (nothing written)"
    assert err.value.status == 1
    cfg = load_config(cell_yaml)
    assert cfg.gripper.seal_wait_s == 0.3 and cfg.descent.speed != 0.02  # theirs kept, ours not written
    assert (cell_yaml.parent / "my_cell.yaml.bak").read_text() == theirs  # their .bak, not ours
    assert write_config(cell_yaml, {"descent.speed": 0.02}, yes=True, out=lambda s: None)  # run again
    cfg = load_config(cell_yaml)
    assert cfg.gripper.seal_wait_s == 0.3 and cfg.descent.speed == 0.02


def test_the_replace_waits_for_the_lock_of_another_editor(cell_yaml):
    """A writer holding the sidecar lock (mid-replace) keeps this one out until it is done."""
    import fcntl
    import threading

    lock = open(cell_yaml.with_name(f".{cell_yaml.name}.lock"), "a")
    fcntl.flock(lock, fcntl.LOCK_EX)
    done = []
    t = threading.Thread(target=lambda: done.append(
        write_config(cell_yaml, {"gripper.seal_wait_s": 0.3}, yes=True, out=lambda s: None)))
    t.start()
    try:
        t.join(2.0)
        assert t.is_alive() and load_config(cell_yaml).gripper.seal_wait_s != 0.3  # waiting, nothing written
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()
    t.join(60)
    assert done == [True] and load_config(cell_yaml).gripper.seal_wait_s == 0.3
