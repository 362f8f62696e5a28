import subprocess
import sys

import pytest

from cell.config import ConfigError, get_dotted, load_config, set_dotted
from conftest import ROOT, sim_dict, write_config


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "cell.cli", *args], capture_output=True, text=True, cwd=ROOT)


def test_shipped_configs_validate():
    for name in ("sim.yaml", "ur5e_realsense.yaml"):
        cfg = load_config(ROOT / "config" / name)
        assert cfg.cell.id
        assert cfg.safety.max_speed > 0


@pytest.mark.parametrize("mutate, expected", [
    (lambda d: d["camera"].__setitem__("width", -5), "camera.width: Input should be greater than 0"),
    (lambda d: d["safety"]["workspace"].__setitem__("min", [0, 0]), "safety.workspace.min"),
    (lambda d: d["arm"].__setitem__("kind", "kuka"), "arm.kind"),
    (lambda d: d["camera"].__setitem__("colour", "red"), "camera.colour: unknown key"),
    (lambda d: d.pop("bins"), "bins: required field is missing"),
    (lambda d: d["bins"]["pick"].__setitem__("size", [0.3, 0, 0.1]), "bins.pick.size: every bin dimension must be > 0"),
    (lambda d: d["safety"]["workspace"].__setitem__("max", [0, 0, 0]), "workspace min must be below max"),
    (lambda d: d["camera"].pop("intrinsics"), "camera.intrinsics is required"),
])
def test_bad_field_is_named_by_dotted_path(tmp_path, mutate, expected):
    d = sim_dict()
    mutate(d)
    with pytest.raises(ConfigError) as err:
        load_config(write_config(tmp_path, d))
    assert expected in str(err.value)


@pytest.mark.parametrize("section, key, moved_to, value", [
    ("policy", "descent_speed", "descent.speed", 0.03),
    ("policy", "force_threshold", "descent.force_threshold", 15.0),
    ("policy", "approach", "descent.approach", {"guided": False}),
    ("policy", "empty_after_failures", "empty_bin.after_failures", 8),
    ("policy", "empty_depth_tolerance", "empty_bin.depth_tolerance", 0.01),
    ("policy", "empty_detection", "empty_bin.detection", "any"),
    ("policy", "empty_source", "empty_bin.source", "auto"),
    ("training", "retrain_every", "retrain.every", 500),
])
def test_a_key_that_moved_is_named_with_where_it_went(tmp_path, section, key, moved_to, value):
    d = sim_dict()
    d[section][key] = value  # as a file written before the move has it
    with pytest.raises(ConfigError) as err:
        load_config(write_config(tmp_path, d))
    assert str(err.value).splitlines() == [f"{tmp_path / 'cfg.yaml'}: {section}.{key}: unknown key (moved to {moved_to})"]


def test_a_key_unknown_in_its_new_section_is_only_unknown(tmp_path):
    d = sim_dict()
    d["descent"]["descent_speed"] = 0.03  # half-moved: the old name under the new section moved nowhere
    with pytest.raises(ConfigError) as err:
        load_config(write_config(tmp_path, d))
    assert str(err.value).endswith("descent.descent_speed: unknown key")


def test_check_config_cli_exit_codes(tmp_path):
    ok = run_cli("check-config", "config/sim.yaml")
    assert ok.returncode == 0, ok.stderr
    assert "kind: sim" in ok.stdout and "valid" in ok.stdout
    d = sim_dict()
    d["descent"]["speed"] = "fast"
    bad = run_cli("check-config", str(write_config(tmp_path, d)))
    assert bad.returncode == 2
    assert "descent.speed" in bad.stderr and "Traceback" not in bad.stderr
    broken = tmp_path / "broken.yaml"
    broken.write_text("cell: [unclosed\n")
    res = run_cli("check-config", str(broken))
    assert res.returncode == 2 and "not valid YAML at line" in res.stderr
    missing = run_cli("check-config", str(tmp_path / "nope.yaml"))
    assert missing.returncode == 2 and "no such config file" in missing.stderr


def test_cli_help_lists_subcommands():
    res = run_cli("--help")
    assert res.returncode == 0
    for cmd in ("version", "check-config", "run", "status", "pause", "resume", "stop", "reset-bins", "data"):
        assert cmd in res.stdout
    assert run_cli("version").stdout.startswith("cell 0.")


def test_pose_matrix_is_rz_ry_rx():
    import numpy as np

    from cell.config import Pose
    T = Pose(xyz=(1, 2, 3), rpy=(0.1, 0.2, 0.3)).matrix()
    cx, sx, cy, sy, cz, sz = np.cos(.1), np.sin(.1), np.cos(.2), np.sin(.2), np.cos(.3), np.sin(.3)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    assert np.allclose(T[:3, :3], Rz @ Ry @ Rx) and np.allclose(T[:3, 3], [1, 2, 3])


def test_dotted_paths_set_nested_values_but_never_through_a_value():
    d = {"a": {"b": 1}, "n": [1, 2]}
    set_dotted(d, "a.c.d", 3)
    set_dotted(d, "n.1", 5)
    assert d == {"a": {"b": 1, "c": {"d": 3}}, "n": [1, 5]}
    assert get_dotted(d, "a.c.d") == 3 and get_dotted(d, "a.x") is None and get_dotted(d, "a.b.c") is None
    with pytest.raises(TypeError, match=r"^a\.b must be a mapping to set a\.b\.c$"):
        set_dotted(d, "a.b.c", 0)
    assert d["a"]["b"] == 1  # nothing was changed
