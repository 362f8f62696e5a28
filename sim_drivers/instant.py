"""Drivers that answer instantly: a bin of boxes as a height field, seen by a camera looking straight down.

No physics and no sensor model: this is for testing and benchmarking the controller itself (its overhead,
its state machine, its fault handling), where MuJoCo would only add time. Faults can be injected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.base import (
    Arm,
    Camera,
    CameraTimeout,
    ContactResult,
    Frame,
    Gripper,
    ProtectiveStop,
    StopReason,
)
from kinematics.camera import Intrinsics
from sim_drivers.config import InstantArmSection, InstantCameraSection, InstantGripperSection


@dataclass
class BoxItem:
    """An item of the instant world: an upright box on a bin's floor, footprint centre (x, y), size, height."""

    x: float
    y: float
    sx: float
    sy: float
    h: float


def _bin_local(b, x, y):
    """(x, y) in base as offsets along bin `b`'s own axes from the centre of its floor (it may be turned
    about z by its pose's yaw)."""
    cx, cy, _ = b.pose.xyz
    c, s = np.cos(b.pose.rpy[2]), np.sin(b.pose.rpy[2])
    dx, dy = np.asarray(x) - cx, np.asarray(y) - cy
    return c * dx + s * dy, -s * dx + c * dy


def _inside_bin(b, x, y):
    lx, ly = _bin_local(b, x, y)
    return (np.abs(lx) <= b.size[0] / 2) & (np.abs(ly) <= b.size[1] / 2)


class InstantWorld:
    """Two bins of upright boxes (axis-aligned in base); heights are above each bin's floor. `bins` maps A
    and B to a bin with `pose.xyz` (the centre of its floor), `pose.rpy` (a yaw) and `size` (the cell's
    `bins.pick` and `bins.place`)."""

    def __init__(self, bins: dict, seed: int = 0, n_items: int = 12):
        self.n_items = n_items
        self.bins = {"A": bins["A"], "B": bins["B"]}
        self.items: dict[str, list[BoxItem]] = {"A": [], "B": []}
        self.fallen: list[BoxItem] = []  # items let go of outside both bins: on the table or the floor, lost
        self.reset_bins("A", seed)

    def reset_bins(self, pick_bin: str = "A", seed: int | None = None) -> None:
        rng = np.random.default_rng(seed)
        b = self.bins[pick_bin]
        cx, cy, _ = b.pose.xyz
        sx, sy, _ = b.size
        c, s = np.cos(b.pose.rpy[2]), np.sin(b.pose.rpy[2])
        self.items = {"A": [], "B": []}
        for _ in range(self.n_items):
            w, l = rng.uniform(0.04, 0.09, 2)
            rx, ry = abs(c) * w + abs(s) * l, abs(s) * w + abs(c) * l  # clear of the walls of a turned bin
            lx, ly = rng.uniform(-sx / 2 + rx, sx / 2 - rx), rng.uniform(-sy / 2 + ry, sy / 2 - ry)
            self.items[pick_bin].append(BoxItem(cx + c * lx - s * ly, cy + s * lx + c * ly, w, l,
                                                rng.uniform(0.02, 0.08)))

    def bin_at(self, x: float, y: float) -> str | None:
        for name, b in self.bins.items():
            if _inside_bin(b, x, y):
                return name
        return None

    def surface(self, x: float, y: float) -> tuple[float, BoxItem | None]:
        """Height of the top surface at (x, y) and the box there (None for a floor)."""
        name = self.bin_at(x, y)
        floor = self.bins[name].pose.xyz[2] if name else 0.0
        best, top = None, floor
        for box in self.items.get(name, []):
            if abs(x - box.x) <= box.sx / 2 and abs(y - box.y) <= box.sy / 2 and floor + box.h > top:
                best, top = box, floor + box.h
        return top, best

    def move_item(self, box: BoxItem, to_bin: str) -> None:
        for items in self.items.values():
            if box in items:
                items.remove(box)
        b = self.bins[to_bin]
        self.items[to_bin].append(BoxItem(b.pose.xyz[0], b.pose.xyz[1], box.sx, box.sy, box.h))


class InstantCamera(Camera):
    def __init__(self, world: InstantWorld, camera: InstantCameraSection):
        c = camera
        i = c.intrinsics
        self._intr = Intrinsics(c.width, c.height, i.fx, i.fy, i.ppx, i.ppy, i.model, tuple(i.coeffs))
        self.world, self.serial = world, "instant-0"
        self.T = c.T_base_cam.matrix()
        self.n, self.timeouts = 0, 0
        uu, vv = np.meshgrid(np.arange(c.width), np.arange(c.height))
        # Straight-down camera: each pixel's ray meets the plane z=0 at this base-frame (x, y).
        d0 = self.T[2, 3]
        xc, yc = (uu - i.ppx) / i.fx * d0, (vv - i.ppy) / i.fy * d0
        pts = self.T[:3, :3] @ np.stack([xc.ravel(), yc.ravel(), np.full(xc.size, d0)]) + self.T[:3, 3:4]
        self._xy = pts[:2].T.reshape(c.height, c.width, 2)

    def connect(self) -> None: ...

    def close(self) -> None: ...

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    def clock(self) -> float:
        """The instant camera's clock runs at 30 frames a second of frame numbers: the last frame's stamp."""
        return self.n / 30.0

    def inject_timeouts(self, n: int) -> None:
        self.timeouts = n

    def read(self, timeout: float | None = None) -> Frame:
        if self.timeouts:
            self.timeouts -= 1
            raise CameraTimeout("injected camera timeout")
        heights = np.zeros(self._xy.shape[:2], np.float32)
        for name, b in self.world.bins.items():
            z0 = b.pose.xyz[2]
            heights[_inside_bin(b, self._xy[..., 0], self._xy[..., 1])] = z0
            for box in self.world.items[name]:
                m = (np.abs(self._xy[..., 0] - box.x) <= box.sx / 2) & (np.abs(self._xy[..., 1] - box.y) <= box.sy / 2)
                heights[m] = np.maximum(heights[m], z0 + box.h)
        depth = (self.T[2, 3] - heights).astype(np.float32)
        rgb = np.clip(heights[..., None] * 2000 + 60, 0, 255).astype(np.uint8).repeat(3, axis=2)
        self.n += 1
        return Frame(rgb, depth, self._intr, self.serial, self.n / 30.0, self.n, {"depth": depth.copy()})


class InstantArm(Arm):
    """Teleports; joint angles come from the robot model's IK only at contact (for the FK label)."""

    def __init__(self, world: InstantWorld, robot, home_q, compression: float):
        self.world, self.robot, self.compression = world, robot, compression
        self.q = np.asarray(home_q, float)
        self.pose = robot.fk(self.q)
        self.stopped, self.pending_stop, self.held = False, False, None
        self.gripper: InstantGripper | None = None  # the cup on this arm (it seals whoever watches it)

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def joint_positions(self) -> np.ndarray:
        return self.q.copy()

    def joint_speeds(self) -> np.ndarray:
        return np.zeros_like(self.q)  # moves are instantaneous

    def tcp_pose(self) -> np.ndarray:
        return self.pose.copy()

    def inject_protective_stop(self) -> None:
        self.pending_stop = True

    def _motion(self) -> None:
        if self.pending_stop:
            self.stopped, self.pending_stop = True, False
        if self.stopped:
            raise ProtectiveStop("injected protective stop")

    def move_to(self, pose, speed, acceleration) -> None:
        self._motion()
        self.pose = np.array(pose, float)
        # The joints follow the tool, so joint_positions() matches tcp_pose() (a joint move's path is checked
        # from them; the view test draws the arm from them).
        self.q = self.robot.ik(self.pose, self.q)
        if self.gripper is not None:
            self.gripper.touch(None)  # the cup left whatever it touched

    def move_joints(self, q, speed, acceleration) -> None:
        self._motion()
        self.q = np.array(q, float)
        self.pose = self.robot.fk(self.q)
        if self.gripper is not None:
            self.gripper.touch(None)

    def descend_until_contact(self, speed, max_travel, force_threshold, gripper=None) -> ContactResult:
        self._motion()
        x, y, z = self.pose[:3, 3]
        top, box = self.world.surface(x, y)
        comp = self.compression
        stop_z = max(top - comp, z - max_travel)
        reason = StopReason.TRAVEL_LIMIT if stop_z > top - comp + 1e-9 else StopReason.FORCE
        cup = self.gripper
        if cup is not None:
            cup.touch(box if stop_z <= top + 1e-9 else None)
            # With no rise time the seal trips the switch at once; a watched descent then stops on it.
            if gripper is not None and cup.has_seal() and cup.sealed:
                reason = StopReason.VACUUM_SEAL
        self.pose[2, 3] = stop_z
        self.q = self.robot.ik(self.pose, self.q)
        return ContactResult(self.q.copy(), self.pose.copy(), force_threshold, reason, z - stop_z,
                             1.0 if reason == StopReason.VACUUM_SEAL else 0.0, {"surface_z": top})

    def is_protective_stopped(self) -> bool:
        return self.stopped

    def recover(self) -> None:
        self.stopped = False


class InstantGripper(Gripper):
    """Seals on any box it touches with the vacuum on, `rise_s` after the touch on a virtual clock that only
    the seal wait advances (nothing else here takes time)."""

    def __init__(self, arm: InstantArm, rise_s: float = 0.0):
        self.arm, self.on, self.sealed = arm, False, False
        self.rise_s, self.clock = float(rise_s), 0.0
        self._box: BoxItem | None = None  # the box the cup rests on
        self._seal_at: float | None = None  # virtual time the vacuum on it trips the switch
        self.stuck_high = False  # fault injection: the vacuum switch reads a seal whatever the vacuum
        arm.gripper = self

    def touch(self, box: BoxItem | None) -> None:
        """The arm put the cup on `box` (None: lifted it off, or on a floor that does not seal)."""
        if self.sealed:
            return  # it holds what it sealed on
        if box is None:
            self._box, self._seal_at = None, None
            return
        self._box = box
        if self.on and not self.sealed:
            self._seal_at = self.clock + self.rise_s
            self._update()

    def _update(self) -> None:
        if self._seal_at is not None and self.on and self.clock >= self._seal_at - 1e-12:
            self.sealed, self._seal_at = True, None
            self.arm.held = self._box

    def blow_off(self, seconds: float) -> None:
        self.clock += max(float(seconds), 0.0)  # the instant cup lets go at once; the blow-off takes its time

    def wait_seal(self, timeout: float, sealed: bool = True) -> bool:
        if self.has_seal() != sealed:
            if sealed and self._seal_at is not None and self._seal_at - self.clock <= timeout:
                self.clock = self._seal_at
            else:
                self.clock += max(float(timeout), 0.0)
            self._update()
        return self.has_seal() == sealed

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def vacuum_on(self) -> None:
        self.on = True

    def vacuum_off(self) -> None:
        if self.arm.held is not None:  # release over whichever bin the tool is above
            world, box = self.arm.world, self.arm.held
            to = world.bin_at(*self.arm.pose[:2, 3])
            if to:
                world.move_item(box, to)
            else:  # it falls between the bins: out of both
                for items in world.items.values():
                    if box in items:
                        items.remove(box)
                world.fallen.append(box)
            self.arm.held = None
        self.on, self.sealed, self._box, self._seal_at = False, False, None, None

    def has_seal(self) -> bool:
        return self.stuck_high or (self.on and self.sealed)

    def vacuum_level(self) -> float:
        return 1.0 if self.has_seal() else 0.0


def build_instant_cell(camera: InstantCameraSection, arm: InstantArmSection, gripper: InstantGripperSection,
                       bins: dict, robot, seed: int = 0, n_items: int = 12, vacuum_rise_s: float = 0.0):
    """(camera, arm, gripper, reset_bins) sharing one InstantWorld: each driver from its own section, the
    bins A and B (see InstantWorld) and the robot model passed in."""
    world = InstantWorld(bins, seed, n_items)
    instant_arm = InstantArm(world, robot, arm.home_q, gripper.compression)
    return InstantCamera(world, camera), instant_arm, InstantGripper(instant_arm, vacuum_rise_s), world.reset_bins
