"""Bad and hostile configs (issue 10, items 9-11): `cell check-config` says what `cell run` will say.

- check-config runs everything `run` checks before it opens hardware (cell.preflight.preflight): the robot
  model, the safety rules, the files the drivers read, the training settings, the drivers' construction;
- NaN, infinities and absurd sizes are refused by the schema, naming the field, before numpy sees them;
- the YAML loader refuses binary files, deep nesting, huge files and alias bombs with one line.

Every failure is exit 2, a message naming the dotted path, and no traceback.
"""

from __future__ import annotations

import copy
import re
import resource
import subprocess
import sys

import pytest
import yaml

import cell.config
import settings.yaml_read
from cell.cli.main import main
from cell.config import MAX_YAML_DEPTH, ConfigError, load_config, set_dotted
from conftest import ROOT, sim_dict, write_config


@pytest.fixture(autouse=True)
def _at_root(monkeypatch):
    monkeypatch.chdir(ROOT)  # the shipped configs name their item libraries relative to the checkout


def base(tmp_path) -> dict:
    d = sim_dict()
    d["cell"]["data_dir"] = str(tmp_path / "data")
    return d


def check(capsys, path) -> tuple[int, str, str]:
    rc = main(["check-config", str(path)])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


def problem_lines(err: str) -> list[str]:
    """The problems of a ConfigError as the CLI prints it: indented under a verdict (preflight's), or one a line
    after the file's name (the schema's)."""
    return [line.strip() if line.startswith("  ") else line.removeprefix("cell: ").split(": ", 1)[-1]
            for line in err.splitlines() if line.startswith("  ") or SCHEMA_LINE.match(line.removeprefix("cell: "))]


SCHEMA_LINE = re.compile(r"^\S+: [a-z_]+(\.[\w]+)*: ")  # FILE: dotted.path: what is wrong


def set_path(d: dict, dotted: str, value) -> dict:
    d = copy.deepcopy(d)
    set_dotted(d, dotted, value)
    return d


# ------------------------------------------------------------------------------- shipped configs
@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "config").glob("*.yaml")))
def test_shipped_configs_pass_check_config(capsys, name):
    rc, out, err = check(capsys, ROOT / "config" / name)
    assert rc == 0, err
    assert out.startswith(f"# {ROOT / 'config' / name}: valid")


def test_item_libraries_load_with_the_strict_loader():
    for path in (ROOT / "config" / "items").glob("*.yaml"):
        assert cell.config.read_yaml(path, "item library")  # no anchors, no duplicate keys, small


# ------------------------------------------------- item 9: check-config runs run's own checks
def _bins_outside(d):
    d["bins"]["pick"]["pose"]["xyz"] = [2.0, -0.2, 0.0]


def _home_outside(d):
    d["arm"]["home_q"] = [0, 0, 0, 0, 0, 0]


def _replay_missing(d):
    for s in ("camera", "arm", "gripper"):
        d[s]["kind"] = "replay"
    d["camera"]["recording"] = "/nonexistent/store"
    d["camera"].pop("intrinsics")  # a replay camera's come with each recorded frame


# (mutation, the dotted path the one-line problem starts with). Each file passed check-config before
# (it only validated the schema), and `cell run` then refused it (UnsafeConfig), crashed with a traceback
# building the robot or the drivers, crashed at the first poke, or poked nothing forever.
PREFLIGHT_CASES = {
    "bin_outside_workspace": (_bins_outside, "bins.pick"),
    "home_outside_workspace": (_home_outside, "arm.home_q"),
    "descent_faster_than_limit": (lambda d: d["descent"].update(speed=0.2), "descent.speed"),
    "unknown_robot": (lambda d: d["robot"].update(model="ur99"), "robot.model"),
    "missing_urdf": (lambda d: d["robot"].update(model="/nonexistent/arm.urdf"), "robot.model"),
    "missing_calibration": (lambda d: d["robot"].update(calibration="/nonexistent/calibration.conf"),
                            "robot.calibration"),
    "missing_item_library": (lambda d: d["sim"].update(items=["/nonexistent/items.yaml"]), "sim.items"),
    "replay_store_missing": (_replay_missing, "camera.recording"),
    "unknown_backbone": (lambda d: d["training"].update(backbone="resnet9"), "training.backbone"),
    "bad_training_device": (lambda d: d["training"].update(device="tpu"), "training.device"),
    "missing_pretrained_weights": (lambda d: d["training"].update(pretrained="/nonexistent/w.pth"),
                                   "training.pretrained"),
    "wall_margin_fills_the_bin": (lambda d: d["policy"].update(wall_margin=0.2), "policy.wall_margin"),
    "wall_margin_under_cup_radius": (lambda d: d["policy"].update(wall_margin=0.005), "policy.wall_margin"),
    "probe_below_workspace": (lambda d: d["gripper"].update(compression=0.01), "gripper.compression"),
    "camera_looks_away": (lambda d: d["camera"]["T_base_cam"].update(rpy=[0.0, 0.0, 0.0]), "camera.T_base_cam"),
}


@pytest.mark.parametrize("case", sorted(PREFLIGHT_CASES))
def test_check_config_reports_what_run_refuses(tmp_path, capsys, case):
    mutate, field = PREFLIGHT_CASES[case]
    d = base(tmp_path)
    mutate(d)
    load_config(write_config(tmp_path, d))  # the schema alone accepts it: this is preflight's job
    rc, out, err = check(capsys, write_config(tmp_path, d))
    assert rc == 2 and "valid" not in out
    assert "`cell run` would refuse" in err
    assert any(line.startswith(field) for line in problem_lines(err)), err


# The sensor model's parameters used to be a free dict that only building the sim cell (preflight) checked;
# they are a typed section now (issue 11), so the schema itself refuses these, with the same dotted path
# and exit status, before preflight runs.
SCHEMA_CASES = {
    "unknown_sensor_parameter": (lambda d: d["camera"].update(sensor={"bogus": 1}), "camera.sensor.bogus"),
    "bad_sensor_value": (lambda d: d["camera"].update(sensor={"edge_dropout": 7}), "camera.sensor.edge_dropout"),
}


@pytest.mark.parametrize("case", sorted(SCHEMA_CASES))
def test_check_config_reports_what_the_schema_refuses(tmp_path, capsys, case):
    mutate, field = SCHEMA_CASES[case]
    d = base(tmp_path)
    mutate(d)
    with pytest.raises(ConfigError):
        load_config(write_config(tmp_path, d))
    rc, out, err = check(capsys, write_config(tmp_path, d))
    assert rc == 2 and "valid" not in out
    assert any(line.startswith(field) for line in problem_lines(err)), err


def test_data_dir_that_is_a_file(tmp_path, capsys):
    (tmp_path / "data").write_text("not a directory")
    rc, _, err = check(capsys, write_config(tmp_path, base(tmp_path)))
    assert rc == 2
    assert any(line.startswith("cell.data_dir:") for line in problem_lines(err)), err


def test_realsense_driver_construction_is_checked(tmp_path, capsys):
    pytest.importorskip("pyrealsense2")
    d = yaml.safe_load((ROOT / "config" / "ur5e_realsense.yaml").read_text())
    d["camera"]["filters"] = {"bogus": {"x": 1.0}}
    rc, _, err = check(capsys, write_config(tmp_path, d))
    assert rc == 2
    assert any(line.startswith("camera.filters.bogus") for line in problem_lines(err)), err


def test_missing_sdk_is_a_note_not_a_verdict_on_the_file(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # `import pyrealsense2` raises ImportError
    rc, out, err = check(capsys, ROOT / "config" / "ur5e_realsense.yaml")
    assert rc == 0 and "valid" in out
    assert "note:" in err and "pyrealsense2" in err


def test_every_problem_is_reported_one_line_each(tmp_path, capsys):
    d = base(tmp_path)
    d["descent"].update(speed=0.2)
    d["policy"].update(wall_margin=0.2)
    d["sim"]["items"] = ["/nonexistent/items.yaml"]
    d["training"]["backbone"] = "resnet9"
    rc, _, err = check(capsys, write_config(tmp_path, d))
    assert rc == 2
    lines = problem_lines(err)
    for field in ("descent.speed", "policy.wall_margin", "sim.items", "training.backbone"):
        assert any(line.startswith(field) for line in lines), err
    assert err.startswith("cell: ") and len(err.splitlines()) == 1 + len(lines)


@pytest.mark.parametrize("case", ["wall_margin_fills_the_bin", "wall_margin_under_cup_radius",
                                  "probe_below_workspace", "camera_looks_away"])
def test_run_refuses_the_new_geometry_checks_too(tmp_path, case):
    """The daemon gates its start on cell.preflight.check_config: the new checks live there, so `run`
    refuses these files (exit 2) instead of crashing at the first poke or swapping bins forever."""
    from cell.preflight import check_config
    from kinematics import build_robot
    mutate, field = PREFLIGHT_CASES[case]
    d = base(tmp_path)
    mutate(d)
    cfg = load_config(write_config(tmp_path, d))
    assert any(p.startswith(field) for p in check_config(cfg, build_robot(cfg.robot)))


# ------------------------------------------------------ item 10: NaN, infinities, absurd values
NONFINITE_FIELDS = [
    "camera.T_base_cam.xyz.0", "camera.T_base_cam.rpy.2", "camera.intrinsics.fx", "camera.intrinsics.ppy",
    "camera.intrinsics.coeffs.0", "robot.tool_offset.2", "bins.pick.pose.xyz.1", "bins.place.size.0",
    "safety.workspace.min.2", "safety.workspace.max.0", "arm.home_q.3", "safety.max_speed", "safety.clearance",
    "descent.speed", "descent.force_threshold", "gripper.cup_diameter", "training.lr", "sim.timestep",
    "empty_bin.depth_tolerance", "training.depth_scale",
]


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("field", NONFINITE_FIELDS)
def test_non_finite_numbers_are_refused_by_name(tmp_path, field, value):
    d = set_path(base(tmp_path), field, value)
    path = write_config(tmp_path, d)
    assert (".nan" if value != value else ".inf") in path.read_text().lower()  # YAML's own spelling
    with pytest.raises(ConfigError) as err:
        load_config(path)  # the schema refuses it: nothing is built, nothing reaches numpy
    assert f"{field}: Input should be a finite number" in str(err.value)


def test_nan_camera_pose_through_the_cli(tmp_path, capsys):
    d = base(tmp_path)
    d["camera"]["T_base_cam"]["xyz"] = [float("nan"), 0.0, 0.9]
    path = write_config(tmp_path, d)
    rc, _, err = check(capsys, path)
    assert rc == 2 and "camera.T_base_cam.xyz.0: Input should be a finite number" in err
    rc = main(["run", "--config", str(path), "--data", str(tmp_path / "run")])
    assert rc == 2 and not (tmp_path / "run").exists()  # run says the same, before touching anything


def test_realsense_filter_option_nan(tmp_path):
    d = yaml.safe_load((ROOT / "config" / "ur5e_realsense.yaml").read_text())
    d["camera"]["filters"] = {"spatial": {"filter_magnitude": float("nan")}}
    with pytest.raises(ConfigError, match=r"camera\.filters\.spatial\.filter_magnitude: Input should be a finite"):
        load_config(write_config(tmp_path, d))


# (field, value, the bound the message names). Each would size an array or a loop: the sensor model's
# dilation kernel grows with fx (fx 1e300 asked numpy for 178 GiB), n_items drops that many items (a
# reversed range crashed the world, 10**12 asked for 4.6 TiB), the timestep divides the settling time.
ABSURD = [
    ("camera.intrinsics.fx", 1e300, "less than or equal to 100000"),
    ("camera.intrinsics.fy", 1e6, "less than or equal to 100000"),
    ("camera.intrinsics.ppx", 1e9, "outside the image"),
    ("camera.intrinsics.ppy", -5.0, "outside the image"),
    ("camera.width", 10**6, "less than or equal to 4096"),
    ("sim.n_items", [16, 10], "lo <= hi"),
    ("sim.n_items.1", 10**12, "less than or equal to 200"),
    ("sim.n_items.0", -3, "greater than or equal to 0"),
    ("sim.timestep", 1e-300, "greater than or equal to 0.0001"),
    ("sim.seed", -1, "greater than or equal to 0"),
    ("policy.seed", 2**40, "less than or equal to 4294967295"),
    ("safety.workspace.max.0", 1e300, "less than or equal to 100"),
    ("bins.pick.size.0", 1e12, "less than or equal to 100"),
    ("camera.T_base_cam.xyz.2", -1e200, "greater than or equal to -100"),
    ("camera.T_base_cam.rpy.0", 180.0, "less than or equal to 6.2832"),  # degrees where radians belong
    ("robot.tool_offset.0", 1e300, "less than or equal to 100"),
    ("training.epochs", 10**12, "less than or equal to 100000"),
    ("training.batch_size", 10**9, "less than or equal to 65536"),
    ("training.num_workers", 10**6, "less than or equal to 256"),
    ("training.cache_max_mb", 10**15, "less than or equal to 1048576"),
    ("retrain.threads", 10**6, "less than or equal to 1024"),
]


@pytest.mark.parametrize("field, value, bound", ABSURD, ids=[f"{f}={v}" for f, v, _ in ABSURD])
def test_absurd_values_are_refused_before_numpy(tmp_path, field, value, bound):
    d = set_path(base(tmp_path), field, value)
    with pytest.raises(ConfigError) as err:
        load_config(write_config(tmp_path, d))  # refused by the schema: nothing is allocated
    msg = str(err.value)
    shown = field.rsplit(".", 1)[0] if field == "sim.n_items" else field
    assert f"{shown}" in msg and bound in msg, msg


def test_huge_simulated_image_is_refused(tmp_path):
    d = base(tmp_path)  # 4096 x 4096 passes the per-axis bound, but the sensor model would need ~5 GiB a frame
    d["camera"].update(width=4096, height=4096, intrinsics={"fx": 4320.0, "fy": 4320.0, "ppx": 2047.5, "ppy": 2047.5})
    with pytest.raises(ConfigError, match=r"camera\.width: a simulated camera of 4096 x 4096 px .*MAX_SIM_PIXELS"):
        load_config(write_config(tmp_path, d))
    d["camera"]["kind"] = "realsense"  # a real camera's frames are the device's: only the per-axis bound
    d["camera"].pop("intrinsics")
    assert load_config(write_config(tmp_path, d)).camera.width == 4096


def test_schema_rules_driver_construction_used_to_find(tmp_path):
    d = base(tmp_path)
    d["camera"]["kind"] = "instant"  # one instant driver needs all three
    with pytest.raises(ConfigError, match=r"arm\.kind: camera, arm and gripper must all be 'instant'"):
        load_config(write_config(tmp_path, d))
    d = yaml.safe_load((ROOT / "config" / "ur5e_realsense.yaml").read_text())
    d["camera"]["record_to"] = str(tmp_path / "stream.bag")
    with pytest.raises(ConfigError, match=r"camera\.record_to: .*must end in \.db3"):
        load_config(write_config(tmp_path, d))


def test_nul_in_a_path_is_refused(tmp_path):
    d = base(tmp_path)
    d["cell"]["data_dir"] = "data\0evil"
    with pytest.raises(ConfigError, match=r"cell\.data_dir: a path must not contain a NUL character"):
        load_config(write_config(tmp_path, d))


def test_a_huge_value_is_not_echoed_whole(tmp_path):
    d = base(tmp_path)
    d["camera"]["width"] = "x" * 100_000
    with pytest.raises(ConfigError) as err:
        load_config(write_config(tmp_path, d))
    assert "camera.width" in str(err.value) and len(str(err.value)) < 1000


# -------------------------------------------------------------------- item 11: the YAML loader
def single_line_error(capsys, path) -> str:
    rc, out, err = check(capsys, path)
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"cell: {path}: ")
    return err


def test_binary_file(tmp_path, capsys):
    path = tmp_path / "random.yaml"
    path.write_bytes(bytes(range(256)) * 16)
    assert "not a text config file" in single_line_error(capsys, path)


def test_control_characters(tmp_path, capsys):
    path = tmp_path / "nul.yaml"
    path.write_text("cell: {id: a\0b}\n")
    assert "unacceptable character #x0000" in single_line_error(capsys, path)


@pytest.mark.parametrize("shape", ["flow_list", "flow_map", "block"])
def test_deep_nesting(tmp_path, capsys, shape):
    n = 20_000
    path = tmp_path / "deep.yaml"
    if shape == "flow_list":
        path.write_text("cell: " + "[" * n + "]" * n + "\n")
    elif shape == "flow_map":
        path.write_text("cell: " + "{a: " * n + "1" + "}" * n + "\n")
    else:  # block mappings, indented by one space a level (a 20,000-level file would be 200 MB)
        path.write_text("".join(" " * i + f"k{i}:\n" for i in range(200)) + " " * 200 + "v: 1\n")
    assert f"nested more than {MAX_YAML_DEPTH} levels deep" in single_line_error(capsys, path)


def test_ten_megabyte_file_is_not_parsed(tmp_path, capsys):
    path = tmp_path / "big.yaml"
    text = (ROOT / "config" / "sim.yaml").read_text()
    path.write_text(text + ("#" * 79 + "\n") * (10 * 2**20 // 80 + 1))  # a valid config, padded with comments
    assert path.stat().st_size > 10 * 10**6
    err = single_line_error(capsys, path)
    assert "1 MiB size limit" in err and "MAX_CONFIG_BYTES" in err


def test_size_limit_boundary(tmp_path, capsys, monkeypatch):
    path = write_config(tmp_path, base(tmp_path))
    size = path.stat().st_size
    monkeypatch.setattr(settings.yaml_read, "MAX_CONFIG_BYTES", size)
    load_config(path)  # exactly at the limit: parsed
    monkeypatch.setattr(settings.yaml_read, "MAX_CONFIG_BYTES", size - 1)
    with pytest.raises(ConfigError, match="size limit"):
        load_config(path)


BILLION_LAUGHS = ('a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
                  + "".join(f"{n}: &{n} [{', '.join(['*' + p] * 9)}]\n" for p, n in zip("abcdefgh", "bcdefghi"))
                  + "cell: {id: *i, data_dir: data}\n")


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))  # 1 GiB: the bomb expands to ~3 GB


def test_alias_bomb_in_bounded_memory(tmp_path):
    """9**9 strings from 1 KB. Run in a child under a 1 GiB address-space limit, so a loader that
    expanded it dies of MemoryError (a traceback, exit 1) instead of taking the machine with it."""
    path = tmp_path / "lol.yaml"
    path.write_text(BILLION_LAUGHS)
    res = subprocess.run([sys.executable, "-m", "cell.cli", "check-config", str(path)], capture_output=True,
                         text=True, cwd=ROOT, preexec_fn=_limit_memory, timeout=300)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "are not allowed in a config" in res.stderr


def test_any_anchor_or_alias_is_refused(tmp_path, capsys):
    text = (ROOT / "config" / "sim.yaml").read_text()
    path = tmp_path / "anchor.yaml"
    path.write_text(text.replace("  kind: sim\n  width: 128", "  kind: sim\n  width: &w 128", 1))
    assert "anchors (&w) are not allowed" in single_line_error(capsys, path)
    path.write_text("x: &x 1\ny: *x\n")
    assert "are not allowed in a config" in single_line_error(capsys, path)


def test_integer_too_long_to_convert(tmp_path, capsys):
    path = tmp_path / "digits.yaml"
    path.write_text("camera: {width: " + "9" * 5000 + "}\n")  # Python refuses int() past 4300 digits
    assert "an integer of 5000 digits is too long" in single_line_error(capsys, path)


def test_duplicate_section_is_refused(tmp_path, capsys):
    path = tmp_path / "dup.yaml"
    path.write_text((ROOT / "config" / "sim.yaml").read_text() + "\ncamera: {kind: sim}\n")
    assert "duplicate key 'camera'" in single_line_error(capsys, path)


@pytest.mark.parametrize("text, expected", [
    ("", "the file is empty"),
    ("- just\n- a list\n", "the top level must be a mapping"),
    ("a: 1\n---\nb: 2\n", "expected a single document"),
    ("cell: !!python/object:os.system {}\n", "could not determine a constructor"),
])
def test_other_malformed_files(tmp_path, capsys, text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert expected in single_line_error(capsys, path)


def test_directory_instead_of_a_file(tmp_path, capsys):
    assert "cannot read" in single_line_error(capsys, tmp_path)


def test_override_into_a_non_mapping(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("cell: 5\n")
    with pytest.raises(ConfigError, match=r"cell must be a mapping to set cell\.data_dir"):
        load_config(path, overrides={"cell.data_dir": "x"})
