"""The sim camera of the emulator's own bin world, served over its admin port, and `EmulatorCamera`, the
cell-side `Camera` that reads it (config `camera.kind: ur_emulator`). The cell then sees exactly the
world the emulated arm touches: the items it pokes, carries and drops."""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable

import numpy as np

from drivers.base import Camera, CameraTimeout, Frame
from kinematics.camera import Intrinsics
from sim_drivers.ur_emulator.admin import AdminClient, AdminError


def frame_to_bytes(frame: Frame) -> tuple[dict, bytes]:
    buf = io.BytesIO()
    arrays = {"rgb": frame.rgb, "depth": frame.depth}
    arrays.update({f"gt_{k}": v for k, v in frame.ground_truth.items() if isinstance(v, np.ndarray)})
    np.savez(buf, **arrays)
    meta = {"intrinsics": frame.intrinsics.to_dict(), "serial": frame.serial, "timestamp": frame.timestamp,
            "frame_number": frame.frame_number}
    return meta, buf.getvalue()


def frame_from_bytes(meta: dict, blob: bytes) -> Frame:
    with np.load(io.BytesIO(blob)) as z:
        arrays = {k: z[k] for k in z.files}
    gt = {k[3:]: v for k, v in arrays.items() if k.startswith("gt_")}
    return Frame(arrays["rgb"], arrays["depth"], Intrinsics.from_dict(meta["intrinsics"]), meta["serial"],
                 float(meta["timestamp"]), int(meta["frame_number"]), gt)


class FrameServer:
    """Renders the emulator's world on request (under the controller lock: a consistent scene), with the
    emulated arm drawn at its actual joint angles (`joints`: the arm the cell commands, not the sim cell's
    own). Frames are stamped on the host's wall clock at the render, as a RealSense stamps in its global
    time domain, so the cell (EmulatorCamera.clock, time.time()) can tell a frame taken before its arm stopped."""

    def __init__(self, camera, lock, joints: Callable[[], np.ndarray] | None = None):
        self.camera, self.lock = camera, lock
        if joints is not None:
            camera.joints = joints

    def frame_message(self) -> tuple[dict, bytes]:
        with self.lock:
            stamp = time.time()
            frame = self.camera.read()
        frame.timestamp = stamp
        return frame_to_bytes(frame)


class EmulatorCamera(Camera):
    def __init__(self, host: str = "127.0.0.1", port: int = 30200, timeout: float = 5.0):
        self.host, self.port, self.timeout = host, port, timeout
        self._admin: AdminClient | None = None
        self._intrinsics: Intrinsics | None = None
        self.serial = f"ur-emulator-{host}:{port}"

    @classmethod
    def from_config(cls, camera, arm) -> EmulatorCamera:
        """`camera`: its own section (the read timeout); `arm`: the UR arm's section, whose host and
        emulator_port are the emulator's address."""
        return cls(arm.host, arm.emulator_port, camera.timeout_s)

    def connect(self) -> None:
        self._admin = AdminClient(self.host, self.port, self.timeout)
        self._intrinsics = self.read().intrinsics

    def close(self) -> None:
        if self._admin is not None:
            self._admin.close()
            self._admin = None

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intrinsics is None:
            raise RuntimeError("EmulatorCamera: connect() first")
        return self._intrinsics

    def read(self, timeout: float | None = None) -> Frame:
        if self._admin is None:
            raise RuntimeError("EmulatorCamera: connect() first")
        if timeout is not None:
            self._admin.timeout = timeout
        try:
            reply, blob = self._admin.request("frame")
        except AdminError as exc:
            raise CameraTimeout(f"{self.serial}: no frame ({exc})") from None
        frame = frame_from_bytes(reply, blob)
        self.serial = frame.serial
        return frame

    def status(self) -> dict:
        """The emulator's state (for logs and tests)."""
        return json.loads(json.dumps(self._admin("status")))
