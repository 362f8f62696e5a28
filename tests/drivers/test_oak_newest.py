"""OAK: the newest frame, the IR illuminators and the host clock, with the real depthai where it runs
without a device (a host-side Sync node in a host-only pipeline, real MessageQueues, the calibration) and
a fake of the device's IR calls where it does not."""

from __future__ import annotations

import time
from datetime import timedelta

import numpy as np
import pytest
import yaml

dai = pytest.importorskip("depthai")

from cell.config import ConfigError, parse_config  # noqa: E402
from conftest import ROOT  # noqa: E402
from drivers.base import CameraTimeout, DriverError  # noqa: E402
from drivers.oak import NewestPairs, OakCamera, newest_queue, set_ir_illuminators, sync_node  # noqa: E402
from test_oak import CH, CW, ScriptedSession, colour_frame, depth_frame  # noqa: E402

FPS = 30


@pytest.fixture(scope="module")
def calib():
    """A colour camera's calibration (CAM_A at 1280x720), all the driver reads of it."""
    c = dai.CalibrationHandler()
    c.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, [[800.0, 0, 640.0], [0, 800.0, 360.0], [0, 0, 1]], 1280, 720)
    return c


def pair(seq: int, t: float):
    rgb = colour_frame(np.full((CH, CW, 3), seq, np.uint8), seq=seq, t=t)
    depth = depth_frame(np.full((CH, CW), 700 + seq, np.uint16))
    depth.setSequenceNum(seq)
    depth.setTimestamp(timedelta(seconds=t))
    return rgb, depth


class HostSyncSession:
    """The driver's own Sync node and newest-frame queue, run on the host in a host-only pipeline: frames
    sent in are paired by depthai exactly as on the device."""

    serial = "HOST-SYNC"

    def __init__(self, calibration):
        self.calibration = calibration
        self.pipeline = dai.Pipeline(False)
        sync = sync_node(dai, self.pipeline, FPS)
        sync.setRunOnHost(True)
        self.inputs = sync.inputs["rgb"].createInputQueue(), sync.inputs["depth"].createInputQueue()
        self.out = newest_queue(sync.out)
        self.pairs = NewestPairs(self.out)
        self.pipeline.start()
        self.seq = 0

    def capture(self, n: int) -> list[float]:
        """n pairs captured 1/30 s apart, stamped on depthai's host clock as a device's are; waits until the
        Sync node has passed the last one on."""
        stamps = []
        for _ in range(n):
            t = dai.Clock.now().total_seconds()
            for q, frame in zip(self.inputs, pair(self.seq, t)):
                q.send(frame)
            self.seq, stamps = self.seq + 1, [*stamps, t]
            time.sleep(1 / FPS)
        deadline = time.monotonic() + 5
        while not self.out.has() and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.05)  # let a late group land too
        return stamps

    def get(self, timeout):
        return self.pairs.get(timeout)

    def close(self):
        self.pipeline.stop()
        self.pipeline.wait()


# ------------------------------------------------------------------------------------------ newest
def test_the_loop_gets_the_newest_pair_not_the_oldest(calib):
    session = HostSyncSession(calib)
    cam = OakCamera(CW, CH, warmup_frames=0, session_factory=lambda *a: session)
    with cam:
        stamps = session.capture(4)  # four pairs while the arm moved
        f = cam.read(timeout=1.0)
        assert f.frame_number == 3  # the newest of the four (a queue of four handed out number 0)
        assert f.timestamp == pytest.approx(stamps[3], abs=1e-6) and f.timestamp_domain == "host_steady"
        with pytest.raises(CameraTimeout):
            cam.read(timeout=0.1)  # no pair handed out twice
        session.capture(1)
        assert cam.read(timeout=1.0).frame_number == 4


def test_a_queue_holding_several_is_drained_to_the_newest():
    queue = dai.MessageQueue("pairs", 4, False)
    for seq in range(4):
        group = dai.MessageGroup()
        group["rgb"], group["depth"] = pair(seq, 1.0 + seq / FPS)
        queue.send(group)
    rgb, depth = NewestPairs(queue).get(0.1)
    assert (rgb.getSequenceNum(), depth.getSequenceNum()) == (3, 3) and queue.getSize() == 0
    assert NewestPairs(queue).get(0.01) is None


def test_frames_are_stamped_on_the_clock_the_camera_reads(calib):
    """getTimestamp() is depthai's host-synced steady clock; clock() reads the same one (CLOCK_MONOTONIC), so
    the loop can tell a frame exposed after the arm stopped from one exposed before."""
    session = HostSyncSession(calib)
    with OakCamera(CW, CH, warmup_frames=0, session_factory=lambda *a: session) as cam:
        t_stop = cam.clock()
        session.capture(1)
        f = cam.read(timeout=1.0)
        now = cam.clock()
    assert t_stop < f.timestamp < now
    assert cam.clock() == pytest.approx(time.monotonic(), abs=0.01)


def test_a_closed_queue_is_a_lost_link_that_reconnects(calib):
    """A closed depthai queue raises MessageQueue.QueueException, which is no RuntimeError: it must reconnect
    like an XLink error, not escape as a traceback."""
    closed = dai.MessageQueue("gone", 1, False)
    closed.close()
    sessions = []

    def factory(*args):
        s = ScriptedSession(calib, "ff")
        if not sessions:  # one frame (the warm-up), then its queue is closed under it
            scripted = s.get
            s.get = lambda timeout: scripted(timeout) if s.i == 0 else NewestPairs(closed).get(timeout)
        sessions.append(s)
        return s

    with OakCamera(CW, CH, warmup_frames=1, backoff_s=0.001, session_factory=factory) as cam:
        with pytest.raises(CameraTimeout, match="link lost"):
            cam.read()
        assert (len(sessions), cam.reconnects, sessions[0].closed) == (2, 1, True)
        assert cam.read().frame_number == 2  # the rebooted device's first frame was dropped while it warmed up
    assert cam.warmup_dropped == 2


def test_warmup_after_a_reconnect(calib):
    opened = []

    def factory(*args):
        opened.append(ScriptedSession(calib, "fff" if not opened else "ffff"))
        return opened[-1]

    with OakCamera(CW, CH, retries=1, warmup_frames=2, backoff_s=0.001, session_factory=factory) as cam:
        assert cam.read().frame_number == 3
        with pytest.raises(CameraTimeout, match="rebooted and reconnected"):
            cam.read(timeout=0.01)
        assert cam.read().frame_number == 3  # frames 1 and 2 of the rebooted device were dropped
    assert cam.warmup_dropped == 4


# ------------------------------------------------------------------------------------ IR illuminators
class FakeIrDevice:
    """The IR calls of a dai.Device: getIrDrivers, setIrLaserDotProjectorIntensity, setIrFloodLightIntensity."""

    def __init__(self, drivers=(("LM3644", 2, 0x63),), accepts=True):
        self.drivers, self.accepts, self.dot, self.flood = list(drivers), accepts, 0.0, 0.0

    def getIrDrivers(self):
        return self.drivers

    def setIrLaserDotProjectorIntensity(self, intensity, mask=-1):
        self.dot = intensity
        return self.accepts

    def setIrFloodLightIntensity(self, intensity, mask=-1):
        self.flood = intensity
        return self.accepts


def test_the_fake_has_the_real_devices_calls():
    for name in ("getIrDrivers", "setIrLaserDotProjectorIntensity", "setIrFloodLightIntensity"):
        assert callable(getattr(dai.Device, name)) and callable(getattr(FakeIrDevice, name)), name


def ir_factory(calib, **device_kw):
    opened = []

    def factory(*args):
        s = ScriptedSession(calib, "f" if not opened else "ff")
        s.device = FakeIrDevice(**device_kw)
        opened.append(s)
        return s
    return factory, opened


def test_ir_is_set_at_every_connect(calib):
    factory, opened = ir_factory(calib)
    with OakCamera(CW, CH, retries=1, warmup_frames=0, backoff_s=0.001, session_factory=factory,
                   ir_dot_projector=0.6, ir_flood_light=0.2) as cam:
        assert (opened[0].device.dot, opened[0].device.flood) == (0.6, 0.2)
        cam.read()
        with pytest.raises(CameraTimeout, match="rebooted"):
            cam.read(timeout=0.01)
        assert (opened[1].device.dot, opened[1].device.flood) == (0.6, 0.2)  # the rebooted device, set again


def test_ir_left_alone_when_not_configured(calib):
    factory, opened = ir_factory(calib)
    with OakCamera(CW, CH, warmup_frames=0, session_factory=factory, ir_flood_light=0.3):
        assert (opened[0].device.dot, opened[0].device.flood) == (0.0, 0.3)


def test_a_camera_without_ir_refuses_a_nonzero_intensity(calib):
    factory, opened = ir_factory(calib, drivers=())
    cam = OakCamera(CW, CH, warmup_frames=0, session_factory=factory, ir_dot_projector=0.5)
    with pytest.raises(DriverError, match=r"^camera\.ir_dot_projector: OAK OAK-1 has no IR illuminators \(an OAK-D Pro "
                                          r"has them\): set it to null or 0$"):
        cam.connect()
    assert opened[0].closed
    set_ir_illuminators(FakeIrDevice(drivers=()), "OAK-1", 0.0, 0.0)  # off is off on any model


def test_a_refused_intensity_is_named():
    with pytest.raises(DriverError, match=r"^camera\.ir_flood_light: OAK X refused intensity 0\.4"):
        set_ir_illuminators(FakeIrDevice(accepts=False), "X", None, 0.4)


def test_ir_from_config():
    data = yaml.safe_load((ROOT / "config/sim.yaml").read_text())
    data["camera"] = {"kind": "oak", "width": CW, "height": CH, "T_base_cam": data["camera"]["T_base_cam"],
                      "ir_dot_projector": 0.7, "ir_flood_light": 0.0}
    cam = OakCamera.from_config(parse_config(data).camera)
    assert (cam.ir_dot_projector, cam.ir_flood_light) == (0.7, 0.0)
    data["camera"]["ir_dot_projector"] = 1.5
    with pytest.raises(ConfigError, match=r"camera\.ir_dot_projector"):
        parse_config(data)
