"""`cell camera view`: the bins, the workspace, the camera-clear arm and the last pokes drawn into the camera's
colour and depth images (cell/bringup/camera_view.py), checked against the simulated cell's ground truth: the drawn
rim outline lies on the rendered rim, a mis-set camera.T_base_cam moves it off, pokes land at their g."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from cell.bringup.camera_view import POKE, RIM, read_pokes, render_view
from cell.cli.main import main
from cell.config import load_config
from cell.hardware import build_camera
from cell.safety import SafetyLimits
from conftest import ROOT, sim_dict, write_config
from kinematics.arm_view import ARM_SEGMENTATION_ID
from store import Poke, Store

SIZE = 256  # px: twice the shipped sim camera's, so that a bin wall's 15 mm top is ~5 px wide
SHARP = {"camera.width": SIZE, "camera.height": SIZE, "camera.intrinsics.fx": 270.0, "camera.intrinsics.fy": 270.0,
         "camera.intrinsics.ppx": 127.5, "camera.intrinsics.ppy": 127.5, "sim.n_items": [4, 4]}


def sim_frame(overrides):
    cfg = load_config(ROOT / "config/sim.yaml", {**SHARP, **overrides})
    camera = build_camera(cfg)
    camera.joints = lambda: np.asarray(cfg.arm.camera_clear.q)  # the arm out of the bins' view, as for a capture
    return cfg, camera.read()


def inner_rim_distance(frame, cfg, name):
    """Per pixel, the distance (px) to the nearest pixel of bin `name`'s inner rim edge in the rendered frame's
    ground truth: a wall-top pixel (at the rim's height) next to one lower down inside the bin's footprint.
    Also the pixels near the arm, where the rim cannot be seen."""
    box = SafetyLimits(cfg).bins[name]
    model = frame.intrinsics
    T = cfg.camera.T_base_cam.matrix()  # the sim camera is where the config says: the truth
    pc = model.deproject_image(frame.ground_truth["depth"]).reshape(-1, 3)
    pb = (pc @ T[:3, :3].T + T[:3, 3]).reshape(SIZE, SIZE, 3)
    seg = frame.ground_truth["segmentation"]
    with np.errstate(invalid="ignore"):
        wall_top = (np.abs(pb[..., 2] - box.hi[2]) < 0.003) & (seg == -1)
        inside = box.inside_xy(pb.reshape(-1, 3)).reshape(SIZE, SIZE)
        lower_inside = (pb[..., 2] < box.hi[2] - 0.006) & inside & (seg != ARM_SEGMENTATION_ID)
    edge = wall_top & (cv2.dilate(lower_inside.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    assert edge.sum() > 200, "the rendered bin shows no rim"
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
    near_arm = cv2.dilate((seg == ARM_SEGMENTATION_ID).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    return dist, near_arm


def drawn(image, colour):
    return np.all(image == np.array(colour, np.uint8), axis=-1)


@pytest.mark.parametrize("yaw", [0.0, 0.3])
def test_the_rim_outline_is_drawn_where_the_configured_camera_sees_the_rim(yaw):
    cfg, frame = sim_frame({"bins.pick.pose.rpy": [0.0, 0.0, yaw]})
    colour = render_view(frame, cfg, scale=1, legend=False)[:, :SIZE]
    # A camera believed 2 cm off in x and y of where it is (a bad hand-eye calibration), same frame.
    x, y, z = cfg.camera.T_base_cam.xyz
    wrong = load_config(ROOT / "config/sim.yaml", {**SHARP, "bins.pick.pose.rpy": [0.0, 0.0, yaw],
                                                   "camera.T_base_cam.xyz": [x + 0.02, y + 0.02, z]})
    off = render_view(frame, wrong, scale=1, legend=False)[:, :SIZE]
    for name in ("A", "B"):
        dist, near_arm = inner_rim_distance(frame, cfg, name)
        for image, good in ((colour, True), (off, False)):
            px = drawn(image, RIM[name]) & ~near_arm
            assert px.sum() > 300, f"rim {name}: too little of the outline drawn ({px.sum()} px)"
            d = dist[px]
            if good:  # every drawn pixel within a couple of px of the rim's inner edge
                assert np.median(d) <= 1.0 and np.percentile(d, 95) <= 2.0, (name, yaw, np.percentile(d, [50, 95]))
            else:
                assert np.median(d) >= 3.0, (name, yaw, np.median(d))


def test_stored_pokes_are_drawn_at_their_g(tmp_path):
    cfg, frame = sim_frame({"cell.data_dir": str(tmp_path / "data")})
    h, w = SIZE, SIZE
    with Store.open(tmp_path / "data", cell_id="t") as store:
        for g, y, size in (((10.0, 10.0), 1, SIZE), ((60.0, 200.0), 1, SIZE), ((150.0, 40.0), 0, SIZE),
                           ((100.0, 60.0), 1, SIZE // 2)):  # the last at half the resolution: g scales with it
            rgb, depth = np.zeros((size, size, 3), np.uint8), np.full((size, size), 0.8, np.float32)
            store.append(Poke(rgb=rgb, depth=depth, g=g, y=y, z=0.01, z_cam=0.89, episode=0, bin="A",
                              intrinsics={"width": size, "height": size, "fx": 270.0 * size / SIZE,
                                          "fy": 270.0 * size / SIZE, "ppx": size / 2 - 0.5, "ppy": size / 2 - 0.5},
                              T_base_cam=cfg.camera.T_base_cam.matrix(), reason="force"))
    pokes = read_pokes(cfg.cell.data_dir, 3)
    assert [(p.u, p.v, p.y) for p in pokes] == [(60.0, 200.0, 1), (150.0, 40.0, 0), (100.0, 60.0, 1)]
    assert read_pokes(tmp_path / "nowhere", 3) == []
    view = render_view(frame, cfg, pokes, scale=1, legend=False)
    for (u, v), y in (((60, 200), 1), ((150, 40), 0), ((200, 120), 1)):
        for panel in (0, w):  # in the colour and the depth image
            assert tuple(view[v, u + panel]) == POKE[y], (u, v, y)
    assert tuple(view[10, 10]) != POKE[1]  # the oldest poke is not among the last three
    assert view.shape == (h, 2 * w, 3)


def test_the_command_writes_a_png_of_both_images_at_the_enlarged_size(tmp_path, capsys):
    d = sim_dict()
    d["cell"]["data_dir"] = str(tmp_path / "data")
    path = write_config(tmp_path, d)
    with Store.open(tmp_path / "data", cell_id="t") as store:
        store.append(Poke(rgb=np.zeros((128, 128, 3), np.uint8), depth=np.full((128, 128), 0.8, np.float32), g=(40.0, 90.0),
                          y=0, episode=0, bin="A", intrinsics={"width": 128, "height": 128, "fx": 135.0, "fy": 135.0,
                                                               "ppx": 63.5, "ppy": 63.5},
                          T_base_cam=np.eye(4), reason="force"))
    assert main(["camera", "view", "--config", str(path), "--out", str(tmp_path / "out")]) == 0
    assert "wrote" in capsys.readouterr().out
    img = cv2.imread(str(tmp_path / "out" / "view.png"))
    assert img is not None and img.shape == (512, 1024, 3)  # 128 px frames enlarged 4 times, side by side
    s = 4
    u, v = (np.array([40.0, 90.0]) + 0.5) * s - 0.5
    assert tuple(img[int(round(v)), int(round(u))][::-1]) == POKE[0]  # BGR on disk
    assert drawn(img[..., ::-1], RIM["A"]).sum() > 500 and drawn(img[..., ::-1], RIM["B"]).sum() > 500


def test_live_keeps_refreshing_the_png_until_ctrl_c(tmp_path):
    d = sim_dict()
    d["cell"]["data_dir"] = str(tmp_path / "data")
    path = write_config(tmp_path, d)
    png = tmp_path / "out" / "view.png"
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "camera", "view", "--config", str(path), "--out",
                             str(tmp_path / "out"), "--live", "--every", "0.1"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            # Ctrl-C as on a terminal: a shell's background job (`cmd &`) hands its children
                            # SIGINT ignored, and a Python started so never sees KeyboardInterrupt.
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        stamps = set()
        deadline = time.monotonic() + 30
        while len(stamps) < 3 and time.monotonic() < deadline and proc.poll() is None:
            if png.exists():
                stamps.add(png.stat().st_mtime_ns)
            time.sleep(0.02)
        assert len(stamps) >= 3, "view.png was not rewritten"
        assert cv2.imread(str(png)).shape == (512, 1024, 3)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, out
    assert f"refreshing {png}" in out and "stopped after" in out
