"""The pick loop's camera side: frames exposed with the arm at rest, and the next poke's frame taken on a carry.

A frame the policy chooses from must show the pile as the arm will find it: exposed after the arm came to rest
(`settled`, `after`: stale frames queued in the driver are dropped), from a camera that may time out now and then
(`read`: retries with backoff, then CameraFault). After a carry the next poke's frame is taken at the place bin, or
on the way there, wherever the view test (kinematics.arm_view) finds the arm out of the pick bin's image
(`carry_watch`, `after_carry`), so the next poke skips the move to the camera-clear pose. The moves themselves
(to the clear pose, the carry) are the loop's (`cell.loop.PickLoop`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from cell.config import Config
from cell.hardware import Hardware
from drivers.base import CameraTimeout, Frame
from kinematics import IKError
from kinematics.arm_view import arm_hides_bin

STILL_RAD = 2e-4  # joint readings this close, STILL_DT apart, mean the arm has stopped (encoder noise: ~1e-5)
STILL_DT = 0.02  # s between joint readings while waiting for the arm to stand still
STILL_RAD_S = 0.01  # rad/s: joint speeds under this mean the arm has stopped (0.6 deg/s; at rest a UR reads ~1e-4)
STILL_POLL = 0.004  # s between looks at the joint speeds (the RTDE rate)
STILL_TIMEOUT = 2.0  # s: an arm still creeping after a blocking move returned is logged, not waited on for ever
REACHED_M = 1e-3  # a move's end is reached within this (a controller stops a fraction of a mm short)
CARRY_SAMPLES = 11  # poses along a carry checked by the view test before it starts (4 cm apart on 0.4 m)


def wait_until_still(arm, sleep: Callable[[float], None] = time.sleep) -> bool:
    """Waits until the arm stands still: the joint speeds its driver reports under STILL_RAD_S, or, where it
    reports none, two joint readings STILL_DT apart within STILL_RAD. False if it still moves after
    STILL_TIMEOUT. (A blocking move returns when the controller says it is done; a tracking arm may still
    be settling.)"""
    qd = arm.joint_speeds()
    if qd is not None:
        for _ in range(int(STILL_TIMEOUT / STILL_POLL)):
            if np.max(np.abs(qd)) < STILL_RAD_S:
                return True
            sleep(STILL_POLL)
            qd = arm.joint_speeds()
        return False
    q = arm.joint_positions()
    for _ in range(int(STILL_TIMEOUT / STILL_DT)):
        sleep(STILL_DT)
        q2 = arm.joint_positions()
        if np.max(np.abs(q2 - q)) < STILL_RAD:
            return True
        q = q2
    return False


class CameraFault(RuntimeError):
    """The camera kept timing out after every retry."""


class FrameCapture:
    """Reads the camera for the pick loop, and keeps the frame a carry took ahead for the next poke.
    `arm` is the loop's SafeArm (read only here), `robot` its kinematic model."""

    def __init__(self, cfg: Config, hw: Hardware, arm, robot, log: Callable[..., None],
                 sleep: Callable[[float], None] = time.sleep):
        self.cfg, self.hw, self.arm, self.robot, self.log, self.sleep = cfg, hw, arm, robot, log, sleep
        self.T_base_cam = cfg.camera.T_base_cam.matrix()
        self._ahead: tuple[str, Frame] | None = None  # (pick bin, frame) captured on the way to the place bin
        self._end_hides = False  # the last carry's view test: the arm at the place bin hides the pick bin

    def forget(self) -> None:
        """The bins may have changed (a refill, parking): a frame taken ahead no longer shows them."""
        self._ahead = None

    def take_ahead(self, pick_bin: str) -> Frame | None:
        """The frame the last carry took of `pick_bin`, once (None: none taken, or of the other bin)."""
        ahead, self._ahead = self._ahead, None
        return ahead[1] if ahead is not None and ahead[0] == pick_bin else None

    def settled(self) -> float | None:
        """Waits until the arm stands still (a blocking move returns when the controller says it is done; a
        tracking arm may still be settling), then returns the camera's clock: a frame stamped later than
        this was exposed with the arm at rest. None: the camera's frames are recorded (no live clock)."""
        if not wait_until_still(self.arm, self.sleep):
            self.log("arm_not_still", note=f"joints still moving {STILL_TIMEOUT} s after the move returned")
        return self.hw.camera.clock()

    def after(self, t_stop: float | None) -> Frame:
        """The first frame stamped after `t_stop` (the camera's clock when the arm came to rest): frames
        exposed before it (queued in the driver, or in flight while the arm moved) are read and dropped.
        More than a second of stale frames means the camera's timestamps are not on its own clock()."""
        c = self.cfg.camera
        for n in range(c.fps + 1):
            frame = self.read()
            if t_stop is None or frame.timestamp > t_stop:
                if n:
                    self.log("stale_frames", dropped=n)
                return frame
        raise CameraFault(f"camera: {c.fps + 1} frames in a row were stamped before the arm stopped (frame "
                          f"{frame.timestamp:.3f} s, arm at rest at {t_stop:.3f} s): Frame.timestamp is not on the "
                          f"camera's clock()")

    def read(self) -> Frame:
        """A frame, retrying timeouts with exponential backoff; CameraFault when the camera stays silent."""
        c = self.cfg.camera
        for attempt in range(c.retries + 1):
            try:
                return self.hw.camera.read(timeout=c.timeout_s)
            except CameraTimeout as exc:
                self.log("camera_timeout", attempt=attempt + 1, of=c.retries + 1, error=str(exc))
                if attempt < c.retries:
                    self.sleep(min(0.1 * 2 ** attempt, 5.0))
        raise CameraFault(f"camera gave no frame in {c.retries + 1} tries of {c.timeout_s} s")

    # --------------------------------------------------------------------------- the capture ahead
    def _enabled(self) -> bool:
        return self.cfg.arm.capture_ahead and self.cfg.arm.camera_clear is not None

    def hides_bin(self, q: np.ndarray, pick_bin: str) -> bool:
        """The view test (kinematics.arm_view): do the arm's proxies at `q` reach into `pick_bin`'s image?"""
        b = self.cfg.bins.pick if pick_bin == "A" else self.cfg.bins.place
        return arm_hides_bin(self.robot, q, self.T_base_cam, b.pose.matrix(), b.size, self.cfg.arm.view_margin)

    def carry_watch(self, target: np.ndarray, pick_bin: str) -> Callable[[], None] | None:
        """What watches the carry to `target` (the place bin, at travel height) and takes the next poke's frame
        on the way, as soon as the arm is out of the pick bin's image for the rest of the carry: the view test
        on CARRY_SAMPLES poses along the straight line (IK) finds the fraction of the way from which every one
        is clear, and the frame is read once the tool has passed it and the view test on the actual joints
        agrees. None: no capture ahead (not configured, or the arm at the place bin hides the pick bin)."""
        if not self._enabled():
            return None
        start = self.arm.tcp_pose()
        q, fractions = self.arm.joint_positions(), np.linspace(0.0, 1.0, CARRY_SAMPLES)
        k = len(fractions)  # from fractions[k] on, every sampled pose is clear
        for i in range(len(fractions) - 1, -1, -1):  # from the place bin back: most carries stop at the first look
            T = target.copy()
            T[:3, 3] = start[:3, 3] + fractions[i] * (target[:3, 3] - start[:3, 3])
            try:
                q = self.robot.ik(T, q)
            except IKError:  # no pose to test: not known to be clear
                break
            if self.hides_bin(q, pick_bin):
                break
            k = i
        self._end_hides = k == len(fractions)  # so after_carry need not test the place bin's pose again
        if self._end_hides:
            return None
        from_here = fractions[k]
        p0, d = start[:3, 3], target[:3, 3] - start[:3, 3]
        tried = False

        def watch() -> None:
            nonlocal tried
            if tried:
                return
            along = float(np.dot(self.arm.tcp_pose()[:3, 3] - p0, d)) / max(float(np.linalg.norm(d)), 1e-9)  # m
            passed = along >= from_here * float(np.linalg.norm(d)) - REACHED_M
            if not passed or self.hides_bin(self.arm.joint_positions(), pick_bin):
                return
            tried = True
            try:
                self._ahead = (pick_bin, self.after(self.hw.camera.clock()))
            except CameraFault as exc:
                self.log("capture_ahead_failed", error=str(exc))
                return
            self.log("capture_ahead", frame_number=self._ahead[1].frame_number, during_carry=True)
        return watch

    def after_carry(self, pick_bin: str) -> None:
        """After a carry the arm stands at the place bin: unless the next poke's frame was taken on the way
        (`carry_watch`), take it there where the view test finds the arm out of the pick bin's image region,
        once the arm stands still, and skip the move to the camera-clear pose. A camera fault here only
        costs the shortcut."""
        if not self._enabled() or self._ahead is not None or self._end_hides:
            return
        if self.hides_bin(self.arm.joint_positions(), pick_bin):
            return
        try:
            self._ahead = (pick_bin, self.after(self.settled()))
        except CameraFault as exc:
            self.log("capture_ahead_failed", error=str(exc))
            return
        self.log("capture_ahead", frame_number=self._ahead[1].frame_number, during_carry=False)
