"""The bring-up commands end to end through the real UR driver (ur_rtde, unmodified) against the UR emulator's
bin world: `cell jog`, `cell poke`, `cell calibrate tcp` and `cell calibrate hand-eye`, one emulator for the
module. Its camera renders in the emulator process from where the camera truly is (sim.camera_true_pose, a few
cm and degrees off camera.T_base_cam), and the simulated operator fixes the hand-eye board to the emulated
tool through the emulator's admin port (`board`).

The configs are config/sim_ur.yaml edited with the round-trip YAML editor (its comments kept), with the sim
camera at 320 x 320 px (the same lens): 128 px is too coarse for a board."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cell.cli.main import main
from cell.config import load_config
from conftest import ROOT, emulator_fixtures, pose_error
from conftest import printed_number as _num
from conftest import printed_vector as _vec
from kinematics import build_robot, contact_to_pixel, invert_transform, pose_from_xyz_rpy, transform_points
from kinematics.handeye import pose_to_xyz_rpy
from settings.yaml_edit import edited_text

SIDE = 320
# The camera's mounting error, in its own optical frame: ~27 mm and ~3 deg off its configured pose.
MOUNT_ERROR = pose_from_xyz_rpy([0.02, -0.015, 0.01], [0.03, -0.02, 0.04])
PLACE_FLOOR = np.array([0.45, 0.2, 0.0])  # the middle of the empty place bin's floor (sim_ur.yaml)


def edited(src: Path, dst: Path, updates: dict) -> Path:
    dst.write_text(edited_text(src.read_text(), updates))
    return dst


@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    """The emulator's config: its camera truly at configured @ MOUNT_ERROR, a small pile in the pick bin."""
    pytest.importorskip("rtde_control")
    d = tmp_path_factory.mktemp("emulated_cell")
    f = 135.0 * SIDE / 128
    T_cfg = load_config(ROOT / "config" / "sim_ur.yaml").camera.T_base_cam.matrix()
    xyz, rpy = pose_to_xyz_rpy(T_cfg @ MOUNT_ERROR)
    return edited(ROOT / "config" / "sim_ur.yaml", d / "cell.yaml", {
        "cell.data_dir": str(d / "data"), "retrain.enabled": False, "sim.n_items": [4, 4],
        "arm.frequency_hz": 250.0, "arm.protective_stop_holdoff_s": 0.5, "arm.connect_retries": 3,
        "camera.width": SIDE, "camera.height": SIDE,
        "camera.intrinsics": {"fx": f, "fy": f, "ppx": (SIDE - 1) / 2, "ppy": (SIDE - 1) / 2, "model": "brown_conrady",
                              "coeffs": [0, 0, 0, 0, 0]},
        "sim.camera_true_pose": {"xyz": xyz, "rpy": rpy}})


cfg, emu = emulator_fixtures(time_scale=3.0, extra=("--world", "bins"))


def true_T_base_cam(cfg) -> np.ndarray:
    return cfg.sim.camera_true_pose.matrix()  # what the emulator's SimCamera renders from (sim_cell.build_sim_cell)


@pytest.fixture
def calibrated(cfg_path, cfg, tmp_path) -> Path:
    """The cell's YAML once its camera is calibrated: camera.T_base_cam where the camera truly is."""
    xyz, rpy = pose_to_xyz_rpy(true_T_base_cam(cfg))
    return edited(cfg_path, tmp_path / "cell.yaml", {"camera.T_base_cam": {"xyz": xyz, "rpy": rpy}})


@pytest.fixture
def home(emu):
    """The emulated arm at arm.home_q, standing still, nothing in the cup, no board."""
    emu.admin("board", detach=True)
    return emu.admin("reset")


# -------------------------------------------------------------------------------------------- jog
def test_a_jog_moves_the_emulated_arm_by_exactly_its_step(emu, cfg, calibrated, home, capsys):
    robot = build_robot(cfg.robot)
    start = robot.fk(home["q"])[:3, 3]
    assert main(["jog", "--config", str(calibrated), "--dx", "-0.02", "--dy", "0.01", "--dz", "0.03", "--drz", "10"]) == 0
    out = capsys.readouterr().out
    assert _vec("from tooltip", out) == pytest.approx(start, abs=1e-4)
    st = emu.admin("status")
    assert st["tcp_offset"] == pytest.approx(cfg.robot.tool_offset)  # the driver set robot.tool_offset on the controller
    # Where the emulated joints came to rest: the step exactly, to the controller's accuracy.
    assert np.array(st["tcp"]) - start == pytest.approx([-0.02, 0.01, 0.03], abs=1e-4)
    assert _vec("to   tooltip", out) == pytest.approx(st["tcp"], abs=1e-4)
    turn = _num(r"to   tooltip.*tool yaw ([-+.\d]+) deg", out) - _num(r"from tooltip.*tool yaw ([-+.\d]+) deg", out)
    assert (turn + 180) % 360 - 180 == pytest.approx(10.0, abs=0.02)


def test_a_jog_out_of_the_workspace_is_refused_in_one_line_without_moving(emu, calibrated, home, capsys):
    assert main(["jog", "--config", str(calibrated), "--dx", "0.4"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cell: jog refused:") and "outside the workspace box" in err[0], err
    assert emu.admin("status")["q"] == pytest.approx(home["q"], abs=1e-9)  # the driver was never asked to move


# ------------------------------------------------------------------------------------------- poke
def floor_pixel(cfg) -> np.ndarray:
    """The pixel that truly sees the middle of the place bin's floor."""
    cam = sim_intrinsics(cfg)
    return contact_to_pixel(PLACE_FLOOR, true_T_base_cam(cfg), cam)[0]


def sim_intrinsics(cfg):
    from sim_drivers.sim_cell import camera_intrinsics
    return camera_intrinsics(cfg.camera)


def test_a_poke_at_a_pixel_prints_its_label(emu, cfg, calibrated, home, capsys):
    assert main(["poke", "--config", str(calibrated), "--pixel", *(f"{v:.2f}" for v in floor_pixel(cfg))]) == 0
    out = capsys.readouterr().out
    assert "in bins.place, by the sensor's depth" in out and "not stored" in out
    target, contact = _vec("-> target", out), _vec("contact: tooltip", out)
    assert contact[:2] == pytest.approx(target[:2], abs=1e-3)  # straight down where the pixel deprojects
    # The cup pressed into the floor, no deeper than the loop descends (the cup's compression below the floor).
    assert -cfg.gripper.compression - 5e-4 < contact[2] < 0
    # The label is the FK contact through the (calibrated) camera: its pixel and its depth along the optical axis.
    cam = sim_intrinsics(cfg)
    g, z_cam = contact_to_pixel(contact, true_T_base_cam(cfg), cam)
    assert _vec("label: g =", out) == pytest.approx(g, abs=0.1)
    assert _num(r"z_cam = ([.\d]+) m", out) == pytest.approx(z_cam, abs=2e-4)
    # The emulator's sensor saw the floor at g (its noise at 0.9 m: a few mm).
    T = true_T_base_cam(cfg)
    ray_cam = cam.rays(np.array([g]))[0]  # z = 1: a point's depth is its multiple of the ray
    floor_depth = (PLACE_FLOOR[2] - T[2, 3]) / (T[:3, :3] @ ray_cam)[2]
    assert _num(r"sensor depth at g: ([.\d]+) m", out) == pytest.approx(floor_depth, abs=5e-3)
    assert not (Path(cfg.cell.data_dir) / "store.sqlite").exists()


def test_a_dry_run_ends_at_its_standoff_touching_nothing(emu, cfg, calibrated, home, capsys):
    assert main(["poke", "--config", str(calibrated), "--pixel", *(f"{v:.2f}" for v in floor_pixel(cfg)), "--dry-run",
                 "--standoff", "0.03"]) == 0
    out = capsys.readouterr().out
    assert "label:" not in out and "nothing touched" in out
    target = _vec("-> target", out)
    st = emu.admin("status")  # the arm stays where the dry run stopped
    assert np.array(st["tcp"]) == pytest.approx(target + [0.0, 0.0, 0.03], abs=5e-4)
    assert st["tcp"][2] - st["surface_z"] > 0.025  # the floor under the cup, well below it
    assert st["press"] == 0.0 and st["force"] == 0.0 and not st["valve"] and st["vacuum"] == 0.0


# ---------------------------------------------------------------------------------- calibrate tcp
PROBE_SPEED = 0.02  # m/s: slow, so the stop's overshoot past the force threshold stays a fraction of a mm


@pytest.mark.slow  # ~18 s; `cell calibrate tcp` on the sim cell is in the default run
def test_calibrate_tcp_fits_the_emulated_cups_effective_length(emu, cfg, calibrated, home, capsys):
    """The emulated tool is the configured one (the driver sets robot.tool_offset as the controller's TCP); its
    cup (sim_drivers/ur_emulator/arm.py) gives K_SOFT up to `compression`, then the floor pushes back with
    K_HARD. A touch stops at the first RTDE sample over the force threshold, so its tooltip lies
    compression + (F - K_SOFT compression) / K_HARD under the floor, F the force of that sample: 4.5 mm at
    exactly 15 N, a little more for what the arm travelled past the threshold before the host saw it
    (PROBE_SPEED x the emulator's time scale x a few ms: ~0.1-0.3 mm). The effective z is the configured one
    less that."""
    from sim_drivers.ur_emulator.arm import K_HARD, K_SOFT

    path = edited(calibrated, calibrated.with_name("tcp.yaml"), {"descent.speed": PROBE_SPEED})
    before = path.read_text()
    assert main(["calibrate", "tcp", "--config", str(path), "--points", "5", "--yes"]) == 0
    out = capsys.readouterr().out
    comp, threshold = cfg.gripper.compression, cfg.descent.force_threshold
    touches = re.findall(r"tooltip \[([^\]]+)\] m\s+force\s+([.\d]+) N", out)
    assert len(touches) == 5
    depths = []
    for xyz, force in touches:  # each touch's depth is what the cup model gives for the force it stopped at
        depths.append(comp + (float(force) - K_SOFT * comp) / K_HARD)
        assert float(force) >= threshold - 2.0 and float(xyz.split(",")[2]) == pytest.approx(-depths[-1], abs=1.5e-4)
    configured, fitted = cfg.robot.tool_offset[2], load_config(path).robot.tool_offset[2]
    assert fitted == pytest.approx(configured - np.mean(depths), abs=1e-4)  # the grid is symmetric: the mean depth
    at_threshold = configured - comp - (threshold - K_SOFT * comp) / K_HARD  # 0.1455 m: a stop at exactly 15 N
    assert -5e-5 < at_threshold - fitted < 1e-3, fitted  # shorter by the overshoot only: ~0.15 mm here
    assert abs(fitted - (configured - comp)) < 1.5e-3
    assert _num(r"fit residual: rms ([.\d]+) mm", out) < 0.2
    assert "# suction tool: 150 mm along the flange z axis" in path.read_text()  # the comment stays
    assert path.with_name("tcp.yaml.bak").read_text() == before


# -------------------------------------------------------------------------------------- hand-eye
BOARD = ["--squares", "6", "5", "--square", "0.03", "--marker", "0.022"]  # 18 x 15 cm: in view from 0.35-0.55 m


def test_the_emulators_camera_shows_a_board_only_while_attached_where_it_truly_lies(emu, cfg, home):
    """The admin `board` command puts a board in the world the emulator's camera renders (a hand's few mm off where
    asked), the frames show it where its reply says through the camera's true pose, and detach takes it away."""
    from kinematics.charuco import CharucoSpec
    from sim_drivers.ur_emulator.admin import AdminError
    from sim_drivers.ur_emulator.camera import EmulatorCamera

    spec = CharucoSpec(5, 6, 0.05, 0.04)  # 25 x 30 cm: squares of 19 px from 0.9 m
    asked = np.eye(4)
    asked[:3, :3], asked[:3, 3] = np.diag([1.0, -1.0, -1.0]), [0.325, 0.35, 1e-5]  # face up on the place bin's floor
    cam = EmulatorCamera(cfg.arm.host, cfg.arm.emulator_port)
    cam.connect()
    try:
        assert len(spec.detect(cam.read().rgb)[0]) == 0
        reply = emu.admin("board", attach={"squares": [5, 6], "square": 0.05, "marker": 0.04,
                                           "T_base_board": asked.tolist()})["board"]
        T = np.asarray(reply["T_base_board"])
        assert reply["held"] is False and 0 < pose_error(T, asked)[0] < 10 and T[2, 3] == pytest.approx(1e-5)
        ids, px = spec.detect(cam.read().rgb)
        truth = cam.intrinsics.project(
            transform_points(invert_transform(true_T_base_cam(cfg)) @ T, spec.corners[ids]))
        assert len(ids) >= 12 and np.abs(px - truth).max() < 0.5
        assert emu.admin("board", detach=True)["board"] is None
        assert len(spec.detect(cam.read().rgb)[0]) == 0
    finally:
        cam.close()
    with pytest.raises(AdminError, match="exactly one of T_tool_board"):
        emu.admin("board", attach={"squares": [6, 5]})
    with pytest.raises(AdminError, match="4 x 4 rigid transform"):
        emu.admin("board", attach={"T_tool_board": (2 * np.eye(4)).tolist()})
    assert emu.admin("board")["board"] is None


@pytest.mark.slow  # ~8-13 s; tests/bringup/test_calibrate_handeye.py's sim twins are in the default run
def test_hand_eye_finds_where_the_emulators_camera_truly_is(emu, cfg, cfg_path, home, tmp_path, capsys):
    path = edited(cfg_path, tmp_path / "cell.yaml", {})
    truth = true_T_base_cam(cfg)
    assert pose_error(cfg.camera.T_base_cam.matrix(), truth)[0] > 20  # the configured pose is that far off
    # the board beside the tool at home, not beyond it: the far side of home is the edge of the reachable workspace
    rc = main(["calibrate", "hand-eye", "--config", str(path), *BOARD, "--board-offset", "0", "0.14", "0", "--stations", "8",
               "--yes", "--out", str(tmp_path / "r")])
    cap = capsys.readouterr()
    print(cap.out, cap.err)
    assert rc == 0
    mm, deg = pose_error(load_config(path).camera.T_base_cam.matrix(), truth)
    print(mm, deg)
    assert mm < 2.0 and deg < 0.2, (mm, deg)
    assert emu.admin("board")["board"] is None
