"""The bins in the camera's view: `kinematics.camera.view_problem` (one home), `cell check-config` with the template's
datasheet field of view, and the RealSense and OAK drivers at connect with the intrinsics the camera reports (a
software D415 of real librealsense; an OAK's real dai.CalibrationHandler)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from cell.config import parse_config
from cell.preflight import check_config
from conftest import ROOT
from drivers.base import DriverError
from kinematics.arm_view import bins_view_points
from kinematics.camera import Intrinsics, intrinsics_from_fov, pose_from_xyz_rpy, view_problem

DOWN = pose_from_xyz_rpy([0.0, 0.0, 1.0], [np.pi, 0.0, 0.0])  # 1 m over the origin, looking down: u = +x, v = -y


# ------------------------------------------------------------------------------------------ the projection
def test_view_problem_names_the_worst_point_its_edge_and_pixels():
    cam = Intrinsics(100, 80, 50.0, 50.0, 49.5, 39.5, "none")  # margin: 2 px (2 % of 80)
    assert view_problem({"a": [0.0, 0.0, 0.0], "b": [0.9, 0.0, 0.0]}, DOWN, cam, "the image") is None  # u 94.5 of 0..99
    msg = view_problem({"a": [0.0, 0.0, 0.0], "b": [1.1, 0.0, 0.0], "c": [0.0, 0.85, 0.0]}, DOWN, cam, "the image")
    assert msg == ("b at [1.1, 0.0, 0.0] m falls 6 px outside the image past its right edge (pixel [104.5, 39.5] of "
                   "100x80; want 2 px inside) (1 more fall short too)")  # c: v = -3, past the top
    near = view_problem({"n": [0.0, -0.78, 0.0]}, DOWN, cam, "the image")  # v = 78.5: 0.5 px inside the bottom edge
    assert near.startswith("n at [0.0, -0.78, 0.0] m lies 0.5 px inside the image's bottom edge") and "2 px margin" in near
    assert "behind the camera" in view_problem({"up": [0.0, 0.0, 2.0]}, DOWN, cam, "the image")


def test_intrinsics_from_fov_are_the_datasheets_angles():
    m = intrinsics_from_fov(1280, 720, 65.0, 40.0)
    edge = m.rays(np.array([[-0.5, 359.5], [1279.5, 359.5], [639.5, -0.5], [639.5, 719.5]]))
    assert np.degrees(np.arctan(edge[1, 0]) - np.arctan(edge[0, 0])) == pytest.approx(65.0)
    assert np.degrees(np.arctan(edge[3, 1]) - np.arctan(edge[2, 1])) == pytest.approx(40.0)


# ------------------------------------------------------------------------------------------- check-config
def template():
    return yaml.safe_load((ROOT / "config/ur5e_realsense.yaml").read_text())


def test_the_templates_bins_lie_inside_the_d415_depth_image():
    cfg = parse_config(template())
    assert cfg.camera.depth_fov_deg == (65.0, 40.0)
    assert not [p for p in check_config(cfg) if p.startswith("camera.")]
    m = intrinsics_from_fov(cfg.camera.width, cfg.camera.height, *cfg.camera.depth_fov_deg)
    assert view_problem(bins_view_points(cfg.bins), cfg.camera.T_base_cam.matrix(), m, "x", margin_px=150) is None


def test_the_old_layout_across_the_narrow_axis_is_refused_naming_the_corner():
    """The template before issue 25: the bins' 0.74 m run along the D415's 40 degrees, rims outside."""
    d = template()
    d["camera"]["T_base_cam"] = {"xyz": [0.45, 0.0, 1.05], "rpy": [np.pi, 0.0, 0.0]}
    (problem,) = [p for p in check_config(parse_config(d)) if p.startswith("camera.")]
    assert problem.startswith("camera.T_base_cam: bins.place rim corner (-x, +y) at [0.3, 0.37, 0.12] m falls 35 px "
                              "outside the depth image of camera.depth_fov_deg [65.0, 40.0] past its top edge")
    assert "\n" not in problem
    d["camera"].pop("depth_fov_deg")  # no datasheet figure: left to the driver at connect
    assert not [p for p in check_config(parse_config(d)) if p.startswith("camera.")]


def test_the_drivers_builders_hand_the_camera_the_bins_corners():
    pytest.importorskip("pyrealsense2")
    from cell.hardware import build_camera
    cam = build_camera(parse_config(template()))
    assert len(cam.view_points) == 16 and "bins.pick rim corner (+x, -y)" in cam.view_points
    assert np.allclose(cam.view_points["bins.pick rim corner (+x, -y)"], [0.6, -0.37, 0.12])
    assert np.allclose(cam.T_base_cam, parse_config(template()).camera.T_base_cam.matrix())
    # Bring-up (jog, teach, hand-eye, camera view) connects without the check: it is where a wrong pose is put right.
    assert build_camera(parse_config(template()), check_view=False).view_points is None


# --------------------------------------------------------------------------------------- RealSense at connect
def test_realsense_checks_the_colour_depth_and_right_imager_views_at_connect():
    pytest.importorskip("pyrealsense2")
    from test_realsense_options import SoftwareLiveCamera

    # 64x48 at fx 50, principal point (31.5, 23.5): u = 31.5 + 50 x at 1 m; margin 1 px. 55 mm baseline: the
    # right imager sees the same point 2.75 px further left.
    seen = {"floor": [0.0, 0.0, 0.0], "edge": [-0.52, 0.0, 0.0]}  # u 5.5 in the depth image, 2.75 in the right's
    with SoftwareLiveCamera(T_base_cam=DOWN, view_points=seen, warmup_frames=0, source_kw={"baseline_mm": 55.0}):
        pass
    cam = SoftwareLiveCamera(T_base_cam=DOWN, view_points={"bins.pick rim corner (-x, -y)": [-0.6, 0.0, 0.0]},
                             warmup_frames=0, source_kw={"baseline_mm": 55.0})
    with pytest.raises(DriverError) as err:
        cam.connect()
    assert str(err.value) == ("camera.T_base_cam: bins.pick rim corner (-x, -y) at [-0.6, 0.0, 0.0] m falls 2 px outside "
                              "RealSense SW-D415's right imager's image past its left edge (pixel [-1.2, 23.5] of 64x48; "
                              "want 1 px inside): turn or raise the camera (or move the bins)")
    assert cam.sources[0].closed and cam._source is None  # nothing left streaming
    cam = SoftwareLiveCamera(T_base_cam=DOWN, view_points={"c": [0.0, 0.6, 0.0]}, warmup_frames=0)  # v = -6.5
    with pytest.raises(DriverError, match=r"^camera\.T_base_cam: c at .* falls 7 px outside RealSense SW-D415's colour "
                                          r"image past its top edge"):
        cam.connect()


# ---------------------------------------------------------------------------------------------- OAK at connect
def test_oak_checks_the_colour_and_both_stereo_cameras_views_at_connect(tmp_path):
    dai = pytest.importorskip("depthai")
    from drivers.oak import OakCamera, StereoSettings, intrinsics_from_calibration

    S = dai.CameraBoardSocket
    c = dai.CalibrationHandler()  # colour 800 px at 1280x720; mono pair 600 px at 640x400, 7.5 cm apart about it
    c.setCameraIntrinsics(S.CAM_A, [[800.0, 0, 640.0], [0, 800.0, 360.0], [0, 0, 1]], 1280, 720)
    for s in (S.CAM_B, S.CAM_C):
        c.setCameraIntrinsics(s, [[600.0, 0, 320.0], [0, 600.0, 200.0], [0, 0, 1]], 640, 400)
        c.setDistortionCoefficients(s, [0.0] * 14)
    c.setDistortionCoefficients(S.CAM_A, [0.0] * 14)
    c.setCameraExtrinsics(S.CAM_B, S.CAM_C, np.eye(3).tolist(), [-7.5, 0, 0], [-7.5, 0, 0])
    c.setCameraExtrinsics(S.CAM_C, S.CAM_A, np.eye(3).tolist(), [3.75, 0, 0], [3.75, 0, 0])

    class Session:
        serial, calibration, closed = "OAK-1", c, False

        def close(self):
            self.closed = True

    sessions = []

    def factory(*_):
        sessions.append(Session())
        return sessions[-1]

    size = StereoSettings().size  # 800p: the 640x400 calibration scaled up
    mono = intrinsics_from_calibration(c, *size, undistorted=False, socket=S.CAM_B)
    x_left = ((size[0] - 1) - mono.ppx) / mono.fx - 0.0375  # the left camera's right edge, in the colour frame
    with OakCamera(640, 360, warmup_frames=0, session_factory=factory, T_base_cam=DOWN,
                   view_points={"in": [x_left - 0.05, 0.0, 0.0]}) as cam:
        assert cam._session is sessions[0]
    cam = OakCamera(640, 360, warmup_frames=0, session_factory=factory, T_base_cam=DOWN,
                    view_points={"bins.pick rim corner (+x, +y)": [x_left + 0.01, 0.0, 0.0]})  # in colour: u < 639
    with pytest.raises(DriverError, match=r"^camera\.T_base_cam: bins\.pick rim corner \(\+x, \+y\) at .* falls \d+ px "
                                          r"outside OAK OAK-1's left stereo camera's image past its right edge"):
        cam.connect()
    assert sessions[-1].closed and cam._session is None
