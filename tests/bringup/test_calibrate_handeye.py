"""`cell calibrate hand-eye` end to end on the simulated cell, whose camera truly sits a few cm and degrees off
where its config says (sim.camera_true_pose): the board method finds the truth, writes it back keeping the
YAML's comments, refuses a residual above its threshold, and afterwards the labels land on the surface.

The sim camera of config/sim.yaml is 128 x 128 px, too coarse for a board: these tests use a copy of it with
the same lens at 320 x 320 px (camera.width/height and the intrinsics scaled), edited with the round-trip
YAML editor so its comments are the shipped file's.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cell.cli.main import main
from cell.config import load_config
from conftest import ROOT, pose_error
from kinematics import contact_to_pixel, pose_from_xyz_rpy
from kinematics.handeye import pose_to_xyz_rpy
from settings.yaml_edit import edited_text

# The camera's mounting error, in its own optical frame: ~27 mm and ~3 deg off its configured pose.
MOUNT_ERROR = pose_from_xyz_rpy([0.02, -0.015, 0.01], [0.03, -0.02, 0.04])
BOARD = ["--squares", "6", "5", "--square", "0.04", "--marker", "0.03"]  # 24 x 20 cm, seen from ~0.5 m
SIDE = 320


def cell_yaml(path: Path) -> Path:
    text = (ROOT / "config" / "sim.yaml").read_text()
    f = 135.0 * SIDE / 128
    xyz, rpy = pose_to_xyz_rpy(load_config(ROOT / "config" / "sim.yaml").camera.T_base_cam.matrix() @ MOUNT_ERROR)
    path.write_text(edited_text(text, {
        "camera.width": SIDE, "camera.height": SIDE,
        "camera.intrinsics": {"fx": f, "fy": f, "ppx": (SIDE - 1) / 2, "ppy": (SIDE - 1) / 2, "model": "brown_conrady",
                              "coeffs": [0, 0, 0, 0, 0]},
        "sim.camera_true_pose": {"xyz": xyz, "rpy": rpy}, "cell.data_dir": str(path.parent / "data")}))
    return path


def true_T_base_cam(path: Path) -> np.ndarray:
    """Where the simulated camera of this config truly is: what its SimCamera renders from."""
    from sim_drivers.build import build_sim_cell
    return build_sim_cell(load_config(path)).camera.T_base_cam


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    d = tmp_path_factory.mktemp("handeye")
    path = cell_yaml(d / "cell.yaml")
    before = path.read_text()
    rc = main(["calibrate", "hand-eye", "--config", str(path), *BOARD, "--stations", "8", "--yes", "--out", str(d / "report")])
    return path, before, rc, d


def test_board_method_finds_the_true_camera_pose(calibrated):
    path, before, rc, d = calibrated
    assert rc == 0
    original = path.with_name(path.name + ".bak")
    truth = true_T_base_cam(path)
    assert np.allclose(truth, true_T_base_cam(original))  # writing the calibration did not move the camera
    cfg0 = load_config(original)
    assert pose_error(cfg0.camera.T_base_cam.matrix(), truth)[0] > 20  # the config was that far off
    mm, deg = pose_error(load_config(path).camera.T_base_cam.matrix(), truth)
    assert mm < 2.0 and deg < 0.2, (mm, deg)
    result = json.loads((d / "report" / "result.json").read_text())
    assert result["views"] >= 6 and result["reprojection_px"] < 0.5 and result["residual_mm"] < 2.0
    assert (d / "report" / "report.md").is_file() and list((d / "report").glob("station_*.png"))


def test_the_written_yaml_changes_only_the_pose(calibrated):
    path, before, rc, _ = calibrated
    after = path.read_text()
    old, new = before.splitlines(), after.splitlines()
    assert len(old) == len(new)
    changed = [(a, b) for a, b in zip(old, new) if a != b]
    assert len(changed) == 1 and changed[0][1].strip().startswith("T_base_cam: {xyz: [")
    comments = [ln for ln in old if "#" in ln]
    assert len(comments) > 10 and all(ln in new for ln in comments)
    assert path.with_name(path.name + ".bak").read_text() == before


def _floor_label_errors(path: Path, tmp: Path) -> np.ndarray:
    """Pokes on the empty place bin's floor, labelled as the pick loop labels them: for each, the label's
    surface point (its contact, up by the cup's compression) through camera.T_base_cam against the true depth
    the simulated camera saw at the label's pixel (m)."""
    from cell.hardware import build_hardware
    from cell.loop import PickLoop
    from cell.policy import Grasp
    from store import Store

    cfg = load_config(path)
    hw = build_hardware(cfg)
    loop = PickLoop(cfg, hw, Store.open(tmp, cfg.cell.id), sleep=lambda s: None)
    try:
        hw.connect()
        frame = loop.capture()
        truth = frame.ground_truth["depth"]
        cam = frame.intrinsics
        loop.state.pick_bin = "B"
        errors = []
        for dx, dy in [(-0.08, -0.1), (0.08, -0.1), (0.08, 0.1), (-0.08, 0.1)]:
            centre = loop.bin_centre("B")
            target = np.array([centre[0] + dx, centre[1] + dy, centre[2] - cfg.bins.place.size[2] / 2])
            uv, _ = contact_to_pixel(target, loop.T_base_cam, cam)
            grasp = Grasp((float(uv[0]), float(uv[1])), target, False)
            result, success, _ = loop._poke(grasp)
            poke, _ = loop._label(frame, grasp, result, success)
            surface = np.asarray(poke.contact) + [0.0, 0.0, cfg.gripper.compression]
            g, z = contact_to_pixel(surface, np.asarray(poke.T_base_cam), cam)
            u0, v0 = int(np.floor(g[0])), int(np.floor(g[1]))
            a, b = g[0] - u0, g[1] - v0
            z_true = ((1 - a) * (1 - b) * truth[v0, u0] + a * (1 - b) * truth[v0, u0 + 1] + (1 - a) * b * truth[v0 + 1, u0]
                      + a * b * truth[v0 + 1, u0 + 1])  # the floor is a plane: bilinear is exact enough
            errors.append(z - float(z_true))
    finally:
        loop.close()
        hw.close()
    return np.array(errors)


def test_labels_land_on_the_surface_after_the_calibration(calibrated, tmp_path):
    path, before, rc, d = calibrated
    assert rc == 0
    err_before = _floor_label_errors(path.with_name(path.name + ".bak"), tmp_path / "before")
    err_after = _floor_label_errors(path, tmp_path / "after")
    assert np.sqrt(np.mean(err_before**2)) > 3e-3, err_before  # several mm off with the configured pose
    assert np.max(np.abs(err_after)) < 1e-3, err_after


def test_a_residual_above_the_threshold_is_refused_with_nothing_written(tmp_path, capsys):
    path = cell_yaml(tmp_path / "cell.yaml")
    before = path.read_bytes()
    rc = main(["calibrate", "hand-eye", "--config", str(path), *BOARD, "--stations", "6", "--yes",
               "--max-residual-mm", "0.01"])
    assert rc == 1
    assert path.read_bytes() == before and not path.with_name(path.name + ".bak").exists()
    err = capsys.readouterr().err
    assert "refused" in err and "--max-residual-mm" in err and len(err.strip().splitlines()) == 1


def test_the_touch_method_improves_the_pose_from_the_true_corners(tmp_path):
    """The cup touches the corners of a board lying in the empty place bin. Its points are where the board truly
    is to sub-mm (FK at contact, the compression, the simulated operator's centring); the solve, one planar
    board seen from 0.9 m at 320 px, trades tilt against translation (a ~0.2 px corner bias at this scale),
    so it is held to what the method gives here, not to the board method's 2 mm / 0.2 deg."""
    path = cell_yaml(tmp_path / "cell.yaml")
    truth = true_T_base_cam(path)
    rc = main(["calibrate", "hand-eye", "--config", str(path), "--method", "touch", "--squares", "5", "6",
               "--square", "0.05", "--marker", "0.04", "--touches", "6", "--yes", "--out", str(tmp_path / "report")])
    assert rc == 0
    result = json.loads((tmp_path / "report" / "result.json").read_text())
    assert result["touches"] == 6 and result["residual_mm"] < 0.6  # the touches fit the board's geometry
    # where the simulated operator truly laid the board (the same seeded placement on a fresh cell)
    from cell.cli.commands.handeye_cmd import floor_board_pose
    from kinematics import transform_points
    from kinematics.charuco import CharucoSpec
    from sim_drivers.build import build_sim_cell

    spec = CharucoSpec(5, 6, 0.05, 0.04)
    cam = build_sim_cell(load_config(path.with_name(path.name + ".bak")), width=32, height=32).camera
    board = cam.attach_board(spec.image(), spec.size, T_base_board=floor_board_pose(load_config(path), spec, "place"))
    for t in result["per_touch"]:
        true_corner = transform_points(board.T_base_board(), spec.corners[t["corner"]])
        assert np.linalg.norm(np.asarray(t["point_mm"]) / 1e3 - true_corner) < 1e-3, t
    mm0, deg0 = pose_error(load_config(path.with_name(path.name + ".bak")).camera.T_base_cam.matrix(), truth)
    mm, deg = pose_error(load_config(path).camera.T_base_cam.matrix(), truth)
    assert mm < 15 and deg < 1.0 and mm < mm0 / 2 and deg < deg0 / 3, (mm, deg, mm0, deg0)


def test_the_board_is_seen_only_while_attached_from_the_cameras_true_pose(tmp_path):
    from kinematics.charuco import CharucoSpec
    from sim_drivers.build import build_sim_cell
    from sim_drivers.sensor import BOARD_GEOM

    path = cell_yaml(tmp_path / "cell.yaml")
    cfg = load_config(path)
    cell = build_sim_cell(cfg, width=96, height=96)
    cam = cell.camera
    assert np.allclose(cam.T_base_cam, cfg.camera.T_base_cam.matrix() @ MOUNT_ERROR, atol=1e-6)
    spec = CharucoSpec(6, 5, 0.04, 0.03)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.diag([1.0, -1.0, -1.0]), [0.33, 0.3, 1e-5]  # face up on bin B's floor
    plain = cam.read().rgb
    board = cam.attach_board(spec.image(), spec.size, T_base_board=T)
    assert not np.allclose(board.T_base_board(), T)  # a hand-placed board lands a little off where asked
    seen = cam.read().rgb
    cam.detach_board()
    again = cam.read().rgb
    board_px = np.abs(seen.astype(int) - plain.astype(int)).max(axis=2) > 60
    assert board_px.sum() > 200 and (np.abs(again.astype(int) - plain.astype(int)).max(axis=2) > 60).sum() < 5
    assert BOARD_GEOM < -2  # neither a MuJoCo geom nor the arm


def test_write_board_gives_a_printable_board_that_is_detected(tmp_path):
    from PIL import Image

    from kinematics.charuco import CharucoSpec

    assert main(["calibrate", "hand-eye", "--write-board", str(tmp_path / "board.png")]) == 0
    im = Image.open(tmp_path / "board.png")
    assert abs(im.info["dpi"][0] - 300) < 0.01
    spec = CharucoSpec()  # the command's default board
    ids, _ = spec.detect(np.asarray(im.convert("L"))[::4, ::4])
    assert sorted(ids.tolist()) == list(range(len(spec.corners)))
    side_mm = (im.size[0] / 300 * 25.4) - 2 * 10  # minus the margins
    assert side_mm == pytest.approx(spec.size[0] * 1000, abs=1.0)


@pytest.mark.parametrize("rpy", [(3.0, 0.2, -1.0), (-3.1, 0.02, 0.04), (0.3, -1.2, 2.9)])
def test_pose_to_xyz_rpy_inverts_the_config_pose(rpy):
    from kinematics.handeye import pose_to_xyz_rpy
    from settings.base import Pose

    T = Pose(xyz=(0.1, -0.2, 0.9), rpy=rpy).matrix()
    xyz, rpy2 = pose_to_xyz_rpy(T)
    assert np.allclose(Pose(xyz=tuple(xyz), rpy=tuple(rpy2)).matrix(), T, atol=1e-12)
