"""The simulated cell: the bin world with a structured-light camera, a UR5e and a suction gripper.

`build_sim_cell` is the one entry point: it builds the world from the `sim:` section, the bins and the
item library, the drivers from their own `camera`, `arm` and `gripper` sections and the robot model, and
drops a first pile into bin A. Everything random flows from `sim.seed`: the same seed gives the same
scenes and the same frames. (`sim_drivers.build.build_sim_cell` hands it those pieces of a cell config.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.base import Camera, CameraTimeout, Frame
from kinematics import RobotModel
from kinematics.arm_view import arm_capsules
from kinematics.camera import Intrinsics, pose_from_xyz_rpy
from settings.errors import ConfigError
from sim_drivers.config import SensorParams, SimArmSection, SimGripperSection, SimSection, SimulatedCamera
from sim_drivers.scene import Bin
from sim_drivers.sensor import BoardPlane, simulate_depth, trace_scene
from sim_drivers.shading import EglRenderer, paint_board, shade
from sim_drivers.sim_robot import SimArm, SimGripper
from sim_drivers.world import BinWorld


class SimCamera(Camera):
    """An overhead RGB-D camera: ray-cast colour and the structured-light sensor model's depth, with
    ground truth in `Frame.ground_truth`: "depth" (exact, float32 m), "segmentation" (int16 item index,
    -1 for bins and table, -2 (kinematics.arm_view.ARM_SEGMENTATION_ID) for the arm; `world.items[i].name`
    names an item) and "optical_class" (int8 0 diffuse, 1 shiny, 2 transparent, 3 mirror, -1 bins, table
    and arm).

    The arm is drawn from its joint angles (`joints()`, the sim arm's or the emulated arm's) through the
    robot model's FK as capsule proxies (kinematics.arm_view): in depth (and the projector shadow it casts),
    in both colour renderers (the ray-cast shading, and MuJoCo's as extra scene geoms) and in the
    segmentation. Frames are stamped on the world's simulated time, which arm motions advance: `clock()`.

    `T_base_cam` is where the camera truly is (build_sim_cell: sim.camera_true_pose, else camera.T_base_cam);
    the cell only knows camera.T_base_cam. A calibration board is drawn only while one is attached
    (`attach_board`, by `cell calibrate hand-eye`), never in the frames of normal collection."""

    def __init__(self, world: BinWorld, intrinsics: Intrinsics, T_base_cam: np.ndarray,
                 params: SensorParams | None = None, serial: str = "sim-camera", fps: float = 30.0):
        self.world = world
        self._intrinsics = intrinsics
        self.model = intrinsics
        self.T_base_cam = np.asarray(T_base_cam, dtype=float)
        self.params = params or SensorParams()
        self.serial = serial
        self.period = 1.0 / fps
        self.frame_number = 0
        self._timeouts = 0
        self._egl = EglRenderer(world, self.model, self.T_base_cam) if self.params.rgb == "egl" else None
        self.robot: RobotModel | None = None  # with `joints`, what draws the arm (build_sim_cell sets both)
        self.joints: Callable[[], np.ndarray] | None = None
        self.board: MountedBoard | None = None

    def attach_board(self, texture: np.ndarray, size: tuple[float, float], *, T_tool_board: np.ndarray | None = None,
                     T_base_board: np.ndarray | None = None) -> MountedBoard:
        """The simulated operator fixes a calibration board (BoardPlane's texture and size) where asked: to the
        tool at T_tool_board (it then moves with the arm), or lying on a surface at T_base_board. A hand is no
        jig: the board lands a seeded few mm and about a degree off (flat boards stay flat), so what a
        calibration solves for is not what it asked for. Returns the board; `board.T_base_board()` is the truth."""
        if (T_tool_board is None) == (T_base_board is None):
            raise ValueError("attach_board: give exactly one of T_tool_board (held by the tool) or T_base_board (fixed)")
        rng = np.random.default_rng([self.world.seed, 4711])
        xyz, rpy = rng.uniform(-1, 1, 3) * BOARD_PLACEMENT_M, rng.uniform(-1, 1, 3) * BOARD_PLACEMENT_RAD
        if T_tool_board is not None:
            if self.robot is None or self.joints is None:
                raise ValueError("attach_board: a board held by the tool needs the camera's robot model and joints")
            T = np.asarray(T_tool_board, float) @ pose_from_xyz_rpy(xyz, rpy)
        else:  # lying flat: it slides and turns in its plane only
            T = np.asarray(T_base_board, float) @ pose_from_xyz_rpy([xyz[0], xyz[1], 0.0], [0.0, 0.0, rpy[2]])
        self.board = MountedBoard(np.asarray(texture), (float(size[0]), float(size[1])), T, T_tool_board is not None,
                                  self)
        return self.board

    def detach_board(self) -> None:
        """The board is taken away: frames show the cell as it is again."""
        self.board = None

    def clock(self) -> float:
        """The world's simulated time: what `Frame.timestamp` is on."""
        return self.world.time

    def arm_capsules(self) -> list:
        """The arm's proxies now (none without a robot model and a joint source)."""
        if self.robot is None or self.joints is None:
            return []
        return arm_capsules(self.robot, np.asarray(self.joints(), float))

    def connect(self) -> None:
        """Nothing to open: the simulated world lives in this process."""

    def close(self) -> None:
        """Nothing to release."""

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def inject_timeouts(self, n: int) -> None:
        """The next `n` reads raise CameraTimeout (a cable fault, a USB reset)."""
        if n < 0:
            raise ValueError("n must be >= 0")
        self._timeouts = int(n)

    def read(self, timeout: float | None = None) -> Frame:
        if self._timeouts > 0:
            self._timeouts -= 1
            raise CameraTimeout(f"{self.serial}: no frame within {timeout or 'the'} s (injected timeout)")
        self.frame_number += 1
        self.world.advance(self.period)
        # The sensor's noise depends on the world seed and the frame number only: replays are exact.
        rng = np.random.default_rng([self.world.seed, self.frame_number])
        arm = self.arm_capsules()
        board = None if self.board is None else self.board.plane()
        tr = trace_scene(self.world, self.model, self.T_base_cam, arm, board)
        depth = simulate_depth(self.world, tr, self.T_base_cam, self.params, rng)
        if self._egl is not None:
            rgb = paint_board(self._egl.render(arm), tr, self.params, rng)
        else:
            rgb = shade(self.world, tr, self.params, rng)
        optical = np.where(tr.item >= 0, tr.optical, -1).astype(np.int8).reshape(tr.height, tr.width)
        return Frame(rgb=rgb, depth=depth, intrinsics=self._intrinsics, serial=self.serial,
                     timestamp=self.world.time, frame_number=self.frame_number,
                     ground_truth={"depth": tr.true_depth(), "segmentation": tr.segmentation(),
                                   "optical_class": optical})


BOARD_PLACEMENT_M, BOARD_PLACEMENT_RAD = 0.005, 0.02  # how far off a hand-fixed board lands (bounds, uniform)


@dataclass
class MountedBoard:
    """A calibration board in the simulated cell: `T` is T_tool_board when `held` (it moves with the arm, at
    the camera's robot model's FK of the arm's true joints), else T_base_board."""

    texture: np.ndarray
    size: tuple[float, float]
    T: np.ndarray
    held: bool
    camera: SimCamera

    def T_base_board(self) -> np.ndarray:
        if not self.held:
            return self.T
        c = self.camera
        return c.robot.fk(np.asarray(c.joints(), float)) @ self.T

    def plane(self) -> BoardPlane:
        return BoardPlane(self.T_base_board(), self.size, self.texture)


@dataclass
class SimCell:
    camera: SimCamera
    arm: SimArm
    gripper: SimGripper
    world: BinWorld
    # The cell config this was built from, when a cell built it (sim_drivers.build): the scripted oracle and
    # the tests read the loop's settings (safety, policy) there; the drivers never do.
    config: object | None = None

    def reset_bins(self, pick_bin: str = "A", seed: int | None = None) -> None:
        """The operator's reset: clear both bins and drop a fresh random pile (sim.n_items of the
        sim.items kinds) into `pick_bin`, settled with physics. A held item is simply taken away."""
        g = self.gripper
        self.world.held = None
        g.sealed_on, g.touch, g.contact_force, g.seal_since = None, None, 0.0, None
        g.level = 0.02 if g.on else 0.0
        self.world.reset(pick_bin, seed)

    @property
    def escaped(self) -> list[str]:
        """Items that came to rest outside both bins after a release."""
        return self.world.escaped


def camera_intrinsics(camera: SimulatedCamera, width: int | None = None, height: int | None = None) -> Intrinsics:
    """A simulated camera section's intrinsics, optionally rescaled to another image size."""
    i = getattr(camera, "intrinsics", None)  # a real camera's section has none: it reports its own
    if i is None:
        raise ConfigError("camera.intrinsics: required for the simulated camera")
    w, h = width or camera.width, height or camera.height
    sx, sy = w / camera.width, h / camera.height
    # Pixel centres sit at integer coordinates: scale the image edges, not the centres.
    return Intrinsics(w, h, i.fx * sx, i.fy * sy, (i.ppx + 0.5) * sx - 0.5, (i.ppy + 0.5) * sy - 0.5,
                      i.model, tuple(i.coeffs))


def build_sim_cell(camera: SimulatedCamera, arm: SimArmSection, gripper: SimGripperSection, sim: SimSection,
                   bins: dict[str, Bin], safety, robot: RobotModel, serial: str = "sim-camera",
                   width: int | None = None, height: int | None = None) -> SimCell:
    """The simulated cell: a camera section with intrinsics (and `sensor`, the sensor model's parameters),
    the sim arm's and gripper's sections, the world's (`sim`), the bins A and B, the safety limits the arm
    enforces and the robot model. `width`/`height` override the camera's image size."""
    world = BinWorld.from_config(sim, bins, gripper.cup_diameter / 2)
    arm_seq, grip_seq = np.random.SeedSequence([sim.seed, 7]).spawn(2)
    # The camera truly sits at sim.camera_true_pose where one is set; the cell only knows camera.T_base_cam.
    T_true = (sim.camera_true_pose or camera.T_base_cam).matrix()
    cam = SimCamera(world, camera_intrinsics(camera, width, height), T_true,
                    getattr(camera, "sensor", SensorParams()), serial=serial, fps=camera.fps)
    grip = SimGripper(world, gripper, sim, np.random.default_rng(grip_seq))
    sim_arm = SimArm(world, robot, arm, safety, sim, grip, np.random.default_rng(arm_seq))
    cam.robot, cam.joints = robot, lambda: sim_arm.q  # the arm's true angles (the encoders' are noisy)
    cell = SimCell(cam, sim_arm, grip, world)
    cell.reset_bins("A")
    return cell
