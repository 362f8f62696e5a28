"""A read-only filesystem is a run-time failure named in one line, not a traceback or a bad config (issue 22,
item 15): `cell init` printed a traceback, `cell run` exited 2 "refuses this configuration: OSError" though
the config was fine, and the bring-up editor (calibrate, teach, gripper check) would have crashed the same way.

The filesystem is real: a tmpfs mounted here and remounted read-only (root can; elsewhere the tests skip)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from cell.config import write_config
from cell.errors import UserError
from conftest import ROOT

CELL = [sys.executable, "-m", "cell.cli"]


class ReadOnlyMount:
    """A fresh tmpfs at `path`, writable until `read_only()`."""

    def __init__(self, path):
        self.path = path

    def read_only(self) -> None:
        subprocess.run(["mount", "-o", "remount,ro", str(self.path)], check=True, capture_output=True)
        with pytest.raises(OSError):
            (self.path / "probe").write_text("x")


@pytest.fixture
def ro(tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    made = os.geteuid() == 0 and shutil.which("mount") and subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=16m,mode=0755", "tmpfs", str(mnt)], capture_output=True).returncode == 0
    if not made:
        pytest.skip("mounting a tmpfs needs root with CAP_SYS_ADMIN: this machine cannot make a read-only filesystem")
    try:
        yield ReadOnlyMount(mnt)
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def cell(*argv, cwd=ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(CELL + list(argv), capture_output=True, text=True, cwd=cwd, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def one_line(res, status: int) -> str:
    assert res.returncode == status, (res.returncode, res.stderr[-2000:])
    err = res.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def test_init_on_a_read_only_filesystem(ro):
    ro.read_only()
    path = ro.path / "my_cell.yaml"
    err = one_line(cell("init", "--config", str(path), "--template", "sim"), 1)
    assert err.startswith(f"cell: {path}: cannot write it (Read-only file system") and "nothing written" in err
    assert not path.exists()


@pytest.mark.parametrize("existing", [True, False])
def test_run_with_a_read_only_data_dir_is_a_run_time_failure(tmp_path, ro, existing):
    """The config is fine (check-config says valid); its data directory is not writable: exit 1, not 2."""
    data = ro.path / "data"
    if existing:
        data.mkdir()
    ro.read_only()
    text = (ROOT / "config" / "sim.yaml").read_text().replace("data_dir: data/sim", f"data_dir: {data}")
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(text)
    err = one_line(cell("run", "--config", str(cfg), "--max-picks", "1"), 1)
    assert err.startswith(f"cell: {data}") and "cannot write (Read-only file system)" in err, err
    assert f"needs a writable data directory ({data})" in err and "refuses this configuration" not in err


def test_the_bring_up_editor_on_a_read_only_filesystem(ro):
    path = ro.path / "my_cell.yaml"
    shutil.copy(ROOT / "config" / "ur5e_realsense.yaml", path)
    before = path.read_text()
    ro.read_only()
    with pytest.raises(UserError) as err:
        write_config(path, {"gripper.seal_wait_s": 0.3}, yes=True, out=lambda s: None)
    assert err.value.status == 1 and "\n" not in str(err.value)
    assert str(err.value).startswith(f"{path}: cannot write it (Read-only file system")
    assert path.read_text() == before
