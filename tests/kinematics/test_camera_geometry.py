"""Camera model against OpenCV, round trips, point clouds and the base <-> pixel chain."""
import dataclasses
import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from kinematics import (
    Intrinsics,
    contact_to_pixel,
    invert_transform,
    make_transform,
    matrix_to_rotvec,
    pose_from_xyz_rotvec,
    pose_from_xyz_rpy,
    rotvec_to_matrix,
    transform_points,
)

# Realistic, strong-ish distortion (a wide colour lens) so the tests see a real effect.
COEFFS = {
    5: (-0.28, 0.09, 1.2e-3, -6e-4, -0.012),
    8: (0.35, -0.1, 8e-4, -3e-4, 0.02, 0.6, -0.05, 0.03),
    12: (-0.2, 0.05, 1e-3, 5e-4, -0.01, 0.02, -0.01, 0.005, 1e-3, -5e-4, 8e-4, 2e-4),
}


def camera(n=5, model="brown_conrady"):
    return Intrinsics(640, 480, 615.3, 614.9, 322.1, 241.7, model=model, coeffs=COEFFS[n] if n else (0,) * 5)


def points_in_view(rng, n=500, max_angle=0.55):
    """Points in front of the camera, within ~31 deg of the axis (inside the image)."""
    z = rng.uniform(0.3, 2.0, n)
    xy = rng.uniform(-np.tan(max_angle), np.tan(max_angle), (n, 2)) * 0.7
    return np.column_stack([xy[:, 0] * z, xy[:, 1] * z * 0.75, z])


@pytest.mark.parametrize("n", [5, 8, 12])
def test_project_matches_opencv(n):
    cam = camera(n)
    P = points_in_view(np.random.default_rng(n))
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, np.array(cam.coeffs))
    uv = cam.project(P)
    assert uv.shape == (len(P), 2)
    assert np.max(np.abs(uv - ref.reshape(-1, 2))) < 1e-6
    pinhole = camera(0).project(P)
    assert np.max(np.abs(uv - pinhole)) > 5.0  # distortion is really on


@pytest.mark.parametrize("n", [5, 8, 12])
@pytest.mark.parametrize("model", ["brown_conrady", "inverse_brown_conrady"])
def test_deproject_round_trip(n, model):
    cam = camera(n, model)
    P = points_in_view(np.random.default_rng(10 + n))
    back = cam.deproject(cam.project(P), P[:, 2])
    assert np.max(np.abs(back - P)) < 1e-6


def test_deproject_matches_opencv_undistort():
    cam = camera(5)
    rng = np.random.default_rng(3)
    uv = np.column_stack([rng.uniform(20, 620, 300), rng.uniform(20, 460, 300)])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    # OpenCV 5 folds undistortPointsIter into undistortPoints' criteria argument.
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, np.array(cam.coeffs), None, None, None, crit)
    ref = ref.reshape(-1, 2)
    rays = cam.rays(uv)
    assert np.max(np.abs(rays[:, :2] - ref)) < 1e-7  # normalised units: ~6e-5 px


def test_inverse_brown_conrady_deprojects_with_the_polynomial():
    # librealsense's inverse model: deprojection applies the polynomial to the pixel's
    # normalised coordinates directly.
    cam = camera(5, "inverse_brown_conrady")
    k1, k2, p1, p2, k3 = cam.coeffs
    u, v = 500.0, 100.0
    x, y = (u - cam.ppx) / cam.fx, (v - cam.ppy) / cam.fy
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    ux = x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    uy = y * f + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    np.testing.assert_allclose(cam.deproject([[u, v]], [2.0])[0], [2 * ux, 2 * uy, 2.0], atol=1e-12)


@pytest.mark.parametrize("n", [0, 5])
def test_deproject_image(n):
    cam = camera(n)
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.5, 1.5, (cam.height, cam.width))
    depth[10, 20] = 0.0
    depth[30, 40] = np.nan
    cloud = cam.deproject_image(depth)
    assert cloud.shape == (480, 640, 3)
    for v, u in [(0, 0), (479, 639), (241, 322), (100, 500), (400, 30)]:
        np.testing.assert_allclose(cloud[v, u], cam.deproject([[u, v]], [depth[v, u]])[0], atol=1e-12)
    np.testing.assert_array_equal(cloud[10, 20], [0.0, 0.0, 0.0])
    assert np.isnan(cloud[30, 40, 2])
    # The cached grid cannot go stale: intrinsics are frozen, and a changed copy starts without the cache.
    assert cam.deproject_image(depth) is not cloud
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.fx *= 1.1
    wider = dataclasses.replace(cam, fx=cam.fx * 1.1)
    np.testing.assert_allclose(wider.deproject_image(depth)[100, 500], wider.deproject([[500, 100]], [depth[100, 500]])[0])
    assert not np.allclose(wider.deproject_image(depth)[100, 500], cloud[100, 500])


def test_project_behind_camera_is_nan():
    uv = camera(5).project([[0.1, 0.1, -1.0], [0.0, 0.0, 1.0]])
    assert np.all(np.isnan(uv[0]))
    np.testing.assert_allclose(uv[1], [322.1, 241.7])


def test_sdk_distortion_values_are_normalised():
    sdk_model = SimpleNamespace(name="inverse_brown_conrady")  # e.g. pyrealsense2's rs.distortion member
    cam = Intrinsics(1280, 720, 900.0, 901.0, 640.5, 360.5, sdk_model, [0.1, 0, 0, 0, 0])
    assert (cam.model, cam.coeffs) == ("inverse_brown_conrady", (0.1, 0.0, 0.0, 0.0, 0.0))
    np.testing.assert_array_equal(cam.K, [[900.0, 0, 640.5], [0, 901.0, 360.5], [0, 0, 1]])
    bare = Intrinsics(2, 2, 1, 1, 1, 1)
    assert bare.model == "brown_conrady" and not bare.distorted


def test_an_unsupported_distortion_model_is_refused():
    with pytest.raises(ValueError, match="kannala_brandt"):
        Intrinsics(2, 2, 1, 1, 1, 1, model="kannala_brandt")


def test_intrinsics_survive_the_record_round_trip():
    cam = camera(8)
    row = json.loads(json.dumps(cam.to_dict()))  # as a stored record holds them
    back = Intrinsics.from_dict(row)
    assert back == cam and hash(back) == hash(cam)
    pts = np.array([[0.1, -0.05, 0.8], [-0.2, 0.15, 1.1]])
    np.testing.assert_array_equal(back.project(pts), cam.project(pts))
    # An older record without model or coeffs reads as an undistorted pinhole.
    old = Intrinsics.from_dict({k: row[k] for k in ("width", "height", "fx", "fy", "ppx", "ppy")})
    assert old.model == "brown_conrady" and not old.distorted


def test_pose_helpers():
    # rpy: R = Rz(yaw) Ry(pitch) Rx(roll); a yaw of 90 deg maps x to y.
    T = pose_from_xyz_rpy([1, 2, 3], [0, 0, np.pi / 2])
    np.testing.assert_allclose(transform_points(T, [1, 0, 0]), [1, 3, 3], atol=1e-12)
    r, p, y = 0.3, -0.4, 1.1
    R = pose_from_xyz_rpy([0, 0, 0], [r, p, y])[:3, :3]
    Rx, Ry, Rz = (cv2.Rodrigues(np.array(a, float))[0] for a in ([r, 0, 0], [0, p, 0], [0, 0, y]))
    np.testing.assert_allclose(R, Rz @ Ry @ Rx, atol=1e-12)
    rng = np.random.default_rng(5)
    for _ in range(50):
        rv = rng.normal(0, 1.5, 3)
        T = pose_from_xyz_rotvec(rng.normal(size=3), rv)
        np.testing.assert_allclose(T[:3, :3], cv2.Rodrigues(rv)[0], atol=1e-12)
        np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(T[:3, :3])), T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)
        P = rng.normal(size=(7, 3))
        np.testing.assert_allclose(transform_points(invert_transform(T), transform_points(T, P)), P, atol=1e-12)
    # Near pi the rotation vector is still recovered (sign ambiguity aside).
    R_pi = rotvec_to_matrix([0, np.pi - 1e-7, 0])
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(R_pi)), R_pi, atol=1e-9)


def overhead_camera(height=1.2):
    """Camera 1.2 m above the base origin looking straight down: cam x = base x, cam y = -base y."""
    return make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, height])


def test_contact_to_pixel_overhead():
    cam = camera(0)
    T_base_cam = overhead_camera()
    uv, depth = contact_to_pixel(np.array([0.0, 0.0, 0.0]), T_base_cam, cam)
    np.testing.assert_allclose(uv, [cam.ppx, cam.ppy])
    assert depth == pytest.approx(1.2)
    # A point 0.1 m along base +x, 0.2 m up: right of centre, 1.0 m deep.
    uv, depth = contact_to_pixel([0.1, 0.0, 0.2], T_base_cam, cam)
    np.testing.assert_allclose(uv, [cam.ppx + cam.fx * 0.1, cam.ppy], atol=1e-9)
    assert depth == pytest.approx(1.0)
    # Base +y is image up (v decreases).
    uv, _ = contact_to_pixel([0.0, 0.1, 0.0], T_base_cam, cam)
    assert uv[1] < cam.ppy


def test_contact_to_pixel_round_trip_tilted_distorted():
    # Pixel + depth -> a base-frame point -> contact_to_pixel gives the pixel and depth back.
    cam = camera(5)
    T_base_cam = pose_from_xyz_rpy([0.4, -0.2, 1.1], [np.pi - 0.2, 0.15, 0.3])
    rng = np.random.default_rng(6)
    uv = np.column_stack([rng.uniform(0, cam.width, 50), rng.uniform(0, cam.height, 50)])
    depth = rng.uniform(0.6, 1.4, 50)
    P_base = transform_points(T_base_cam, cam.deproject(uv, depth))
    assert np.all(P_base[:, 2] < 0.6)  # below the camera: it looks down at the bin
    for p, uv_i, d_i in zip(P_base, uv, depth):
        got_uv, got_d = contact_to_pixel(p, T_base_cam, cam)
        np.testing.assert_allclose(got_uv, uv_i, atol=1e-6)
        assert got_d == pytest.approx(d_i, abs=1e-9)
