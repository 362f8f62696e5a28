"""RealSense driver against recordings made here with librealsense's own software device and recorder:
a distorted colour stream, a depth stream with its own intrinsics and a rotated, offset extrinsic to
colour, known depths and holes. The expected alignment is computed independently (cv2.projectPoints)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

rs = pytest.importorskip("pyrealsense2")

from cell.config import parse_config  # noqa: E402
from conftest import ROOT
from drivers.base import CameraTimeout, Disconnected, DriverError, EndOfRecording, RecordingError  # noqa: E402
from drivers.realsense import RealSenseCamera  # noqa: E402
from drivers.realsense_playback import Playback  # noqa: E402

# The scene: depth 80x60 (pinhole), colour 96x72 (Brown-Conrady), depth -> colour rotated ~1.9 deg, offset.
DW, DH, CW, CH = 80, 60, 96, 72
SCALE = 1e-4  # 100 um depth units (as on a D405), so the scale's plumbing shows in every value
DEPTH_K = dict(fx=70.0, fy=70.0, ppx=39.5, ppy=29.5)
COLOR_K = dict(fx=80.0, fy=82.0, ppx=47.3, ppy=35.8)
COLOR_COEFFS = [0.08, -0.03, 0.001, -0.0015, 0.005]
R_CD, _ = cv2.Rodrigues(np.deg2rad([-1.0, 1.5, 0.5]))
T_CD = np.array([0.015, 0.002, 0.001])
BOX = (slice(20, 35), slice(30, 50))  # rows, cols of the depth image at 0.6 m
HOLE = (slice(5, 12), slice(5, 15))  # no depth return
N_FRAMES = 5
T0_MS, DT_MS = 1000.0, 1000.0 / 30


def depth_raw(i: int) -> np.ndarray:
    z = np.full((DH, DW), 9000 + 10 * i, np.uint16)  # 0.900 m + 1 mm per frame: the frame index shows
    z[BOX] = 6000
    z[HOLE] = 0
    return z


def color_img(i: int) -> np.ndarray:
    img = np.zeros((CH, CW, 3), np.uint8)
    img[..., 0] = 20 * i
    img[..., 1] = np.arange(CW, dtype=np.uint8)[None, :]
    img[..., 2] = np.arange(CH, dtype=np.uint8)[:, None]
    return img


def _intr(w, h, k, coeffs):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = w, h, k["fx"], k["fy"], k["ppx"], k["ppy"]
    i.model, i.coeffs = rs.distortion.brown_conrady, list(coeffs)
    return i


def _stream(kind, w, h, bpp, fmt, intr, uid):
    s = rs.video_stream()
    s.type, s.index, s.uid, s.width, s.height, s.fps, s.bpp, s.fmt, s.intrinsics = \
        kind, 0, uid, w, h, 30, bpp, fmt, intr
    return s


def make_recording(path: Path, n: int = N_FRAMES, serial: str = "SW-D4XX-1", color_bgr: bool = False) -> Path:
    """A .db3 of `n` depth + colour frames written by rs.software_device through rs.recorder."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.serial_number, serial)
    dev.register_info(rs.camera_info.name, "Software D4xx")
    dsensor, csensor = dev.add_sensor("Depth"), dev.add_sensor("Color")
    dprof = dsensor.add_video_stream(_stream(rs.stream.depth, DW, DH, 2, rs.format.z16,
                                             _intr(DW, DH, DEPTH_K, [0] * 5), 0)).as_video_stream_profile()
    cfmt = rs.format.bgr8 if color_bgr else rs.format.rgb8
    cprof = csensor.add_video_stream(_stream(rs.stream.color, CW, CH, 3, cfmt,
                                             _intr(CW, CH, COLOR_K, COLOR_COEFFS), 1)).as_video_stream_profile()
    ext = rs.extrinsics()
    ext.rotation = list(R_CD.T.ravel())  # librealsense stores rotations column-major
    ext.translation = list(T_CD)
    dprof.register_extrinsics_to(cprof, ext)
    dsensor.add_read_only_option(rs.option.depth_units, SCALE)
    recorder = rs.recorder(str(path), dev)
    sync = rs.syncer()
    dsensor.open(dprof), csensor.open(cprof)
    dsensor.start(sync), csensor.start(sync)
    for i in range(n):
        for sensor, prof, pixels, bpp, width in ((dsensor, dprof, depth_raw(i), 2, DW),
                                                  (csensor, cprof, color_img(i)[..., ::-1] if color_bgr
                                                   else color_img(i), 3, CW)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = np.ascontiguousarray(pixels), bpp, width * bpp
            f.timestamp, f.frame_number, f.profile = T0_MS + i * DT_MS, i, prof
            f.domain = rs.timestamp_domain.hardware_clock
            if sensor is dsensor:
                f.depth_units = SCALE
            sensor.on_video_frame(f)
    for s in (dsensor, csensor):
        s.stop()
        s.close()
    recorder.pause()
    del recorder  # flushes and closes the file
    return path


def expected_aligned(raw: np.ndarray) -> np.ndarray:
    """rs.align's rule, computed independently: each depth pixel's corners are projected into colour
    (cv2.projectPoints) and the covered colour pixels take its (depth-frame) z, nearest wins."""
    out = np.zeros((CH, CW), np.int64)
    v, u = np.nonzero(raw)
    z = raw[v, u] * SCALE
    K = np.array([[COLOR_K["fx"], 0, COLOR_K["ppx"]], [0, COLOR_K["fy"], COLOR_K["ppy"]], [0, 0, 1.0]])
    corners = []
    for off in (-0.5, 0.5):
        P = np.stack([(u + off - DEPTH_K["ppx"]) / DEPTH_K["fx"] * z,
                      (v + off - DEPTH_K["ppy"]) / DEPTH_K["fy"] * z, z], axis=1)
        px, _ = cv2.projectPoints(P @ R_CD.T + T_CD, np.zeros(3), np.zeros(3), K, np.array(COLOR_COEFFS))
        corners.append(np.trunc(px.reshape(-1, 2) + 0.5).astype(int))
    (x0, y0), (x1, y1) = corners[0].T, corners[1].T
    for k in range(len(u)):
        if x0[k] < 0 or y0[k] < 0 or x1[k] >= CW or y1[k] >= CH:
            continue
        block = out[y0[k]:y1[k] + 1, x0[k]:x1[k] + 1]
        block[(block == 0) | (block > raw[v[k], u[k]])] = raw[v[k], u[k]]
    return out


def stable(ref: np.ndarray, r: int = 2) -> np.ndarray:
    """Pixels whose (2r+1)^2 neighbourhood holds one value: away from every edge, where rounding at a
    boundary cannot move the answer."""
    pad = np.pad(ref, r, mode="edge")
    same = np.ones(ref.shape, bool)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            same &= pad[dy:dy + ref.shape[0], dx:dx + ref.shape[1]] == ref
    return same


def colour_pixel_of(u: float, v: float, depth_m: float) -> tuple[int, int]:
    P = np.array([[(u - DEPTH_K["ppx"]) / DEPTH_K["fx"] * depth_m, (v - DEPTH_K["ppy"]) / DEPTH_K["fy"] * depth_m,
                   depth_m]])
    K = np.array([[COLOR_K["fx"], 0, COLOR_K["ppx"]], [0, COLOR_K["fy"], COLOR_K["ppy"]], [0, 0, 1.0]])
    px, _ = cv2.projectPoints(P @ R_CD.T + T_CD, np.zeros(3), np.zeros(3), K, np.array(COLOR_COEFFS))
    return int(round(px[0, 0, 0])), int(round(px[0, 0, 1]))


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return make_recording(tmp_path_factory.mktemp("rs") / "scene.db3")


def read_all(cam: RealSenseCamera, limit: int = 50) -> list:
    frames = []
    with pytest.raises(EndOfRecording, match="end of recording"):
        for _ in range(limit):
            frames.append(cam.read(timeout=1.0))
    return frames


def config_with(camera: dict):
    data = yaml.safe_load((ROOT / "config/sim.yaml").read_text())
    data["camera"] = {"T_base_cam": data["camera"]["T_base_cam"], **camera}
    return parse_config(data)


# ------------------------------------------------------------------------------------------ playback
def test_device_info_from_recording(recording):
    cam = RealSenseCamera.from_config(config_with({"kind": "realsense", "width": CW, "height": CH,
                                                   "recording": str(recording)}).camera)
    with cam:
        assert cam.serial == "SW-D4XX-1"
        assert cam.depth_scale == pytest.approx(SCALE, rel=1e-6)
        i = cam.intrinsics
        assert (i.width, i.height, i.model) == (CW, CH, "brown_conrady")
        assert (i.fx, i.fy, i.ppx, i.ppy) == pytest.approx(tuple(COLOR_K.values()))
        assert i.coeffs == pytest.approx(COLOR_COEFFS, abs=1e-7)
        d = cam.depth_intrinsics
        assert (d.width, d.height) == (DW, DH) and (d.fx, d.ppx) == pytest.approx((70.0, 39.5))
        assert cam.T_color_depth[:3, :3] == pytest.approx(R_CD, abs=1e-6)  # catches a row/column-major mix-up
        assert cam.T_color_depth[:3, 3] == pytest.approx(T_CD, abs=1e-6)
        assert cam.fps == 30


def test_aligned_depth_matches_independent_projection(recording):
    with RealSenseCamera(recording=recording) as cam:
        frames = read_all(cam)
    f = frames[0]
    i = f.frame_number
    ref = expected_aligned(depth_raw(i))
    assert f.depth.shape == (CH, CW) and f.depth.dtype == np.float32
    mask = stable(ref)
    assert mask.sum() > 0.7 * ref.size
    want = np.where(ref == 0, np.nan, ref.astype(np.float32) * np.float32(SCALE))
    np.testing.assert_array_equal(f.depth[mask], want[mask])  # NaN matches NaN
    # Known pixels: the box's centre, the hole's centre, and the strip left of the depth camera's view.
    u, v = colour_pixel_of(39.5, 27.0, 0.6)
    assert f.depth[v, u] == pytest.approx(0.6, abs=1e-6)
    u, v = colour_pixel_of(9.5, 8.5, 0.9)
    assert np.isnan(f.depth[v, u])
    assert np.isnan(f.depth[CH // 2, :3]).all()
    u, v = colour_pixel_of(70.0, 50.0, 0.9)
    assert f.depth[v, u] == pytest.approx(0.9 + 0.001 * i, abs=1e-6)
    assert 0.05 < np.isnan(f.depth).mean() < 0.4


def test_frames_play_in_order_with_their_timestamps(recording):
    with RealSenseCamera(recording=recording, warmup_frames=10) as cam:  # no warm-up on a recording
        frames = read_all(cam)
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(N_FRAMES))  # every frame once, in order: none dropped
    for f in frames:
        i = f.frame_number
        assert f.timestamp == pytest.approx((T0_MS + i * DT_MS) / 1000.0, abs=1e-6)
        np.testing.assert_array_equal(f.rgb, color_img(i))
        assert f.serial == "SW-D4XX-1"
        assert np.nanmax(f.depth) == pytest.approx(0.9 + 0.001 * i, abs=1e-6)


def test_bgr_recording_is_returned_as_rgb(tmp_path):
    path = make_recording(tmp_path / "bgr.db3", n=2, color_bgr=True)
    with RealSenseCamera(recording=path) as cam:
        f = cam.read(timeout=1.0)
    np.testing.assert_array_equal(f.rgb, color_img(f.frame_number))


def test_loop_starts_again(recording):
    with RealSenseCamera(recording=recording, loop=True) as cam:
        numbers = [cam.read(timeout=1.0).frame_number for _ in range(2 * N_FRAMES + 2)]
    assert max(numbers) == N_FRAMES - 1
    assert sum(b < a for a, b in zip(numbers, numbers[1:])) >= 2  # wrapped around at least twice


def test_filters_are_applied(recording):
    with RealSenseCamera(recording=recording, filters={"threshold": {"max_distance": 0.7},
                                                      "decimation": {"magnitude": 2}}) as cam:
        f = cam.read(timeout=1.0)
    assert f.depth.shape == (CH, CW)
    valid = f.depth[~np.isnan(f.depth)]
    assert valid.size > 100 and np.allclose(valid, 0.6, atol=1e-6)  # the 0.9 m floor is cut away


def test_bad_filter_config_names_the_field():
    with pytest.raises(ValueError, match=r"camera\.filters\.spatial\.bogus"):
        RealSenseCamera(filters={"spatial": {"bogus": 1.0}})
    with pytest.raises(ValueError, match=r"camera\.filters\.median"):
        RealSenseCamera(filters={"median": {}})
    with pytest.raises(ValueError, match=r"camera\.filters\.threshold\.max_distance: 99"):
        RealSenseCamera(filters={"threshold": {"max_distance": 99.0}})


@pytest.mark.parametrize("damage", ["missing", "truncated", "random", "wrong_suffix", "directory"])
def test_bad_recordings_fail_clearly(recording, tmp_path, damage):
    path = tmp_path / "bad.db3"
    data = recording.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) * 2 // 3])
    elif damage == "random":
        path.write_bytes(np.random.default_rng(0).bytes(len(data)))
    elif damage == "wrong_suffix":
        path = tmp_path / "scene.mp4"
        path.write_bytes(data)
    elif damage == "directory":
        path = tmp_path / "dir.db3"
        path.mkdir()
    with pytest.raises(RecordingError, match=str(path)) as err:
        RealSenseCamera(recording=path).connect()
    assert "Traceback" not in str(err.value)


def test_random_bag_fails_clearly(tmp_path):
    path = tmp_path / "noise.bag"
    path.write_bytes(np.random.default_rng(1).bytes(5000))
    with pytest.raises(RecordingError, match="noise.bag.*cannot be played"):
        RealSenseCamera(recording=path).connect()


# -------------------------------------------------------------------------------------------- live
def test_no_camera_attached():
    cam = RealSenseCamera(serial="123456")
    if cam.query_serials():
        pytest.skip("a RealSense camera is attached")
    with pytest.raises(Disconnected, match="no RealSense camera found"):
        cam.connect()


def test_wrong_serial_lists_the_cameras_found(monkeypatch):
    cam = RealSenseCamera(serial="999")
    monkeypatch.setattr(cam, "query_serials", lambda: ["111", "222"])
    with pytest.raises(Disconnected, match="serial 999; found: 111, 222"):
        cam.connect()


def test_record_to_is_checked():
    with pytest.raises(ValueError, match="record_to"):
        RealSenseCamera(record_to="out.bag")
    with pytest.raises(ValueError, match="record_to"):
        RealSenseCamera(recording="in.db3", record_to="out.db3")


class FlakyLiveCamera(RealSenseCamera):
    """A 'live' camera whose device is a recording through the real pipeline: it runs dry after its
    frames, like a camera that stops streaming, and comes back after a hardware reset."""

    def __init__(self, source: Path, comes_back: bool = True, **kw):
        super().__init__(**kw)
        self.source, self.comes_back, self.starts, self.reset_calls = source, comes_back, 0, 0

    def open_live_source(self):
        if self.starts and not self.comes_back:
            raise Disconnected("no RealSense camera found")
        self.starts += 1
        return Playback(rs, self.source)

    def hardware_reset(self):
        self.reset_calls += 1


def test_timeouts_lead_to_a_hardware_reset_with_a_reconnect(recording):
    cam = FlakyLiveCamera(recording, retries=2, warmup_frames=1, backoff_s=0.01, timeout_s=0.05)
    with cam:  # the warm-up frame is discarded
        assert [cam.read().frame_number for _ in range(N_FRAMES - 1)] == list(range(1, N_FRAMES))
        with pytest.raises(CameraTimeout, match="1 in a row"):
            cam.read()
        assert cam.reset_calls == 0
        with pytest.raises(CameraTimeout, match="reset and reconnected"):
            cam.read()
        assert (cam.reset_calls, cam.starts, cam.resets) == (1, 2, 1)
        assert cam.read().frame_number == 1  # streaming again from the restarted device, its warm-up frame dropped
        assert cam.warmup_dropped == 2  # one at connect, one after the reset
        with pytest.raises(CameraTimeout, match="1 in a row"):  # the count started again
            for _ in range(N_FRAMES + 1):
                cam.read()


def test_camera_that_never_returns_is_disconnected(recording):
    cam = FlakyLiveCamera(recording, comes_back=False, retries=1, warmup_frames=0, backoff_s=0.001,
                          timeout_s=0.05, reconnect_attempts=3)
    with cam:
        with pytest.raises(Disconnected, match="did not come back after a hardware reset \\(3 tries\\)"):
            for _ in range(N_FRAMES + 1):
                cam.read()


# ---------------------------------------------------------------------------------------- imports
def test_importing_the_driver_does_not_import_depthai():
    code = "import sys, drivers.realsense; assert 'depthai' not in sys.modules, 'depthai imported'"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_missing_sdk_names_the_extra():
    code = ("import sys; sys.modules['pyrealsense2'] = None\n"
            "from drivers.realsense import RealSenseCamera\n"
            "try:\n    RealSenseCamera()\nexcept Exception as e:\n    print(type(e).__name__, e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT).stdout
    assert out.startswith("DriverError") and "pip install 'dbp-cell[realsense]'" in out


def test_driver_error_is_base_of_recording_errors():
    assert issubclass(EndOfRecording, RecordingError) and issubclass(RecordingError, DriverError)
