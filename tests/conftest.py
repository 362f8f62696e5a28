"""Shared fixtures: configs derived from config/sim.yaml, written to a temp dir."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def sim_dict() -> dict:
    return yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())


def write_config(tmp_path: Path, data: dict, name: str = "cfg.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def instant_dict(data_dir: Path) -> dict:
    """The sim cell's geometry with the instant test-double drivers (no physics, no sensor model)."""
    d = copy.deepcopy(sim_dict())
    for section in ("camera", "arm", "gripper"):
        d[section]["kind"] = "instant"
    d["cell"]["data_dir"] = str(data_dir)
    d["retrain"]["enabled"] = False
    d["sim"]["auto_reset_after_swaps"] = 0  # tests of swapping want to see the swap itself
    return d


def daemon_with_a_disk_that_fills(tmp_path: Path, monkeypatch):
    """A daemon on the instant cell whose frame writes fail with ENOSPC while the returned Event is set
    (the store's own disk-full path, without filling a real disk), retrying every 0.05 s."""
    import os
    import threading

    from cell.config import load_config
    from cell.daemon import Daemon
    from store import Store
    cfg = load_config(write_config(tmp_path, instant_dict(tmp_path / "data")))
    d = Daemon(cfg, status_stream=open(os.devnull, "w"))
    d.loop.writer.retry_s = 0.05
    full = threading.Event()
    real = Store._write_frame

    def write_frame(self, rel, **arrays):
        if full.is_set():
            raise OSError(28, "No space left on device")
        return real(self, rel, **arrays)

    monkeypatch.setattr(Store, "_write_frame", write_frame)
    return d, full


@pytest.fixture
def instant_config(tmp_path):
    from cell.config import load_config
    path = write_config(tmp_path, instant_dict(tmp_path / "data"))
    return load_config(path)


@pytest.fixture
def loop(instant_config, tmp_path):
    """A parked pick loop on the instant test-double cell (6 items, seed 3); `loop.events` is its log."""
    from cell.hardware import Hardware
    from cell.loop import PickLoop
    from kinematics import build_robot
    from sim_drivers.build import build_instant_cell
    from store import Store

    robot = build_robot(instant_config.robot)
    cam, arm, grip, reset = build_instant_cell(instant_config, robot, seed=3, n_items=6)
    store = Store.open(tmp_path / "store", cell_id="t")
    events = []
    lp = PickLoop(instant_config, Hardware(cam, arm, grip, reset), store,
                  log=lambda e, **k: events.append((e, k)), sleep=lambda s: None, robot=robot)
    lp.park()
    lp.events = events
    yield lp
    lp.close()
    store.close()


def printed_vector(pattern: str, text: str):
    """The bracketed numbers printed after `pattern` in a command's output (e.g. "tip (m): [0.1, 0.2, 0.3]")."""
    import re

    import numpy as np
    m = re.search(pattern + r"\s*\[([^\]]+)\]", text)
    assert m, f"{pattern!r} not in:\n{text}"
    return np.array([float(v) for v in m.group(1).split(",")])


def printed_number(pattern: str, text: str) -> float:
    """The number `pattern`'s first group matches in a command's output."""
    import re
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in:\n{text}"
    return float(m.group(1))


@pytest.fixture(scope="module")
def torch_one_thread():
    """One torch thread for a module of tiny trainings: on the shared 2-core machine two threads
    oversubscribe and run 2-3x slower. Use: `pytestmark = pytest.mark.usefixtures("torch_one_thread")`."""
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def synthetic_store(path: Path, pokes: int, size: int, per_episode: int) -> Path:
    """A store at `path` of `pokes` synthetic pokes (model.synthetic) at `size` x `size` px, `per_episode`
    pokes to an episode."""
    from model.synthetic import write_synthetic_store
    from store import Store
    with Store.open(path, cell_id="synthetic") as s:
        write_synthetic_store(s, pokes, width=size, height=size, pokes_per_episode=per_episode)
    return path


# ------------------------------------------------------------------ the cell and the UR driver in tests
def cell_status(data: Path) -> dict | None:
    """`cell status --json` of the daemon writing `data`, or None while none answers."""
    out = subprocess.run([sys.executable, "-m", "cell.cli", "status", "--data", str(data), "--json"],
                         capture_output=True, text=True, timeout=30, cwd=ROOT)
    return json.loads(out.stdout) if out.returncode == 0 else None


def wait_until(cond, timeout: float, what: str):
    """cond()'s first truthy value, polled every 0.2 s; AssertionError naming `what` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def wait_for(pred, timeout=20.0, what="condition"):
    """pred()'s first truthy value, polled every 0.05 s; a daemon not answering yet (ControlError) is waited on;
    AssertionError naming `what` after `timeout` s."""
    from cell.control import ControlError
    end = time.time() + timeout
    while time.time() < end:
        try:
            v = pred()
            if v:
                return v
        except ControlError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def connected_ur(cfg):
    """The UR arm and gripper of `cfg`, connected (for a module fixture to yield from), closed after."""
    from drivers.ur import build_ur
    arm, gripper = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
    arm.connect()
    gripper.connect()
    try:
        yield arm, gripper
    finally:
        gripper.close()
        arm.close()


def sim_ur_dict(data_dir: Path, **arm) -> dict:
    """config/sim_ur.yaml for a test: its data in `data_dir`, no retraining, and quick settings for the
    emulator (250 Hz RTDE, a short protective-stop hold-off, few connect retries) updated with `arm`."""
    d = yaml.safe_load((ROOT / "config" / "sim_ur.yaml").read_text())
    d["cell"]["data_dir"] = str(data_dir)
    d["retrain"]["enabled"] = False
    d["arm"].update({"frequency_hz": 250.0, "protective_stop_holdoff_s": 0.5, "connect_retries": 3, **arm})
    # Probing at 0.05 m/s, not the file's 0.1: the tests run the emulator at 2-3 times real time, which makes a
    # late host that much worse. At 0.1 m/s and 3x, a host ~20 ms late (a loaded 2-core CI box) lets the cup press
    # 6 mm on, past the emulator's 150 N force limit: a protective stop, as a real arm gives. (The real cell
    # probes at 0.03 m/s in real time.)
    d["descent"]["speed"] = 0.05
    return d


def sim_ur_cfg_path():
    """A module-scoped `cfg_path` fixture: `sim_ur_dict`'s config (the sim cell on the UR emulator) written to a
    module's own folder, for `emulator_fixtures`. Use: `cfg_path = sim_ur_cfg_path()`."""

    @pytest.fixture(scope="module", name="cfg_path")
    def cfg_path(tmp_path_factory):
        path: Path = tmp_path_factory.mktemp("cfg") / "ur.yaml"
        path.write_text(yaml.safe_dump(sim_ur_dict(path.parent / "data")))
        return path

    return cfg_path


def emulator_fixtures(time_scale: float = 2.0, extra: tuple[str, ...] = (), settings: dict | None = None):
    """The module-scoped `cfg` and `emu` fixtures of a test module with a `cfg_path` fixture: its config
    loaded, and one UR emulator process on it (started at `time_scale` with the command-line `extra`, then
    given the admin `settings`) for all the module's tests. ur_rtde fixes the ports, so only one emulator
    runs at a time (sim_drivers.ur_emulator.testing refuses a second). Use: `cfg, emu = emulator_fixtures()`."""
    from cell.config import load_config
    from sim_drivers.ur_emulator.testing import EmulatorProcess

    @pytest.fixture(scope="module", name="cfg")
    def cfg(cfg_path):
        return load_config(cfg_path)

    @pytest.fixture(scope="module", name="emu")
    def emu(cfg_path, tmp_path_factory):
        em = EmulatorProcess(cfg_path, time_scale=time_scale, log=tmp_path_factory.mktemp("log") / "emulator.log",
                             extra=list(extra)).start()
        if settings:
            em.admin("set", **settings)
        yield em
        em.stop()

    return cfg, emu


# ------------------------------------------------------------------ helpers several test modules share
def cli(*args, timeout: float = 90):
    """`python -m cell.cli ARGS` from the repository root, its output captured as text."""
    return subprocess.run([sys.executable, "-m", "cell.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


def daemon_status(data_dir: Path, **kw) -> dict:
    """The `status` reply of the daemon writing `data_dir`, over its control socket (ControlError if none answers)."""
    from cell.control import request
    return request(data_dir, "status", **kw)


def mount_tmpfs(tmp_path: Path, size: str):
    """A small real filesystem of our own (tmpfs of `size`, e.g. "3m") under `tmp_path`, for full-disk and
    read-only tests (for a fixture to yield from); skipped where this process may not mount (CI and the dev
    machines run as root and may)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def pose_error(A, B) -> tuple[float, float]:
    """(mm, deg) between two 4x4 poses."""
    import numpy as np

    from kinematics import matrix_to_rotvec
    return (float(np.linalg.norm(A[:3, 3] - B[:3, 3]) * 1e3),
            float(np.degrees(np.linalg.norm(matrix_to_rotvec(A[:3, :3].T @ B[:3, :3])))))


def start_daemon(cfg_path, data, *extra):
    """`cell run --config CFG --data DATA EXTRA` in its own process, its output piped."""
    return subprocess.Popen([sys.executable, "-m", "cell.cli", "run", "--config", str(cfg_path), "--data", str(data),
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)


# ------------------------------------------------------------------ tiny store records (the store's tests and others)
META = dict(bin="A", intrinsics={"width": 8, "height": 6, "fx": 5, "fy": 5, "ppx": 4, "ppy": 3},
            T_base_cam=np.eye(4), y=1, reason="vacuum_seal", g_u=1.5, g_v=2.5, z=0.1, z_cam=0.8)


def frame(seed=0, h=6, w=8):
    """A tiny (rgb, depth) pair, seeded, with one depth hole."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 1, (h, w)).astype(np.float32)
    depth[0, 0] = np.nan
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8), depth


def make_poke(episode=0, seed=0, **kw):
    """A whole Poke on a `frame(seed)`, every field set; `kw` overrides any."""
    from store import Poke
    rgb, depth = frame(seed)
    fields = dict(rgb=rgb, depth=depth, g=(1.5, 2.5), y=1, z=0.1, z_cam=0.8, episode=episode, bin="A",
                  intrinsics={"width": 8, "height": 6, "fx": 5.0, "fy": 5.0, "ppx": 4.0, "ppy": 3.0},
                  T_base_cam=np.eye(4), cmd=(2.0, 3.0), contact=np.array([0.1, 0.2, 0.1]), q=np.arange(6.0),
                  force=3.5, vacuum=0.9, reason="vacuum_seal", gt_z_cam=0.79, gt_depth=depth + 0.01,
                  gt_seg=np.full(depth.shape, 2, np.int16), extra={"item": "cup"}, time=1234.5)
    return Poke(**{**fields, **kw})


class Recorder:
    """Wraps an arm and records which commands reached it."""

    def __init__(self, arm):
        self.arm, self.calls = arm, []

    def __getattr__(self, name):
        attr = getattr(self.arm, name)
        if name in ("move_to", "move_joints", "descend_until_contact"):
            def record(*a, **k):
                self.calls.append(name)
                return attr(*a, **k)
            return record
        return attr


@pytest.fixture
def guarded(instant_config):
    """SafeArm over an instant cell's arm, the Recorder of what reached it, and the config."""
    from cell.safety import SafeArm, SafetyLimits
    from kinematics import build_robot
    from sim_drivers.build import build_instant_cell

    robot = build_robot(instant_config.robot)
    _, arm, _, _ = build_instant_cell(instant_config, robot)
    rec = Recorder(arm)
    return SafeArm(rec, SafetyLimits(instant_config), robot), rec, instant_config
