"""What the person at the cell does during the calibration, or the simulated operator in their place: confirm
that the cell is ready, put the board where a method needs it, centre the cup on a corner."""

from __future__ import annotations

import contextlib
import sys
from typing import TYPE_CHECKING

import numpy as np

from cell.errors import UserError

if TYPE_CHECKING:
    from cell.bringup.handeye.session import HandEyeSession

SIM_OPERATOR_SD_M = 0.0003  # how well the simulated operator centres the cup on a corner (per axis)


def can_confirm(yes: bool) -> None:
    """Someone can answer `confirm`: checked before the arm first moves."""
    if not yes and not sys.stdin.isatty():
        raise UserError("cell calibrate hand-eye: no terminal to confirm on (the arm is about to move); run it at a "
                        "terminal, or pass --yes from a script once the board is in place and the cell is clear")


def confirm(message: str, yes: bool) -> None:
    """What the operator must do before the arm moves on; Enter (or --yes) goes on."""
    print(message, flush=True)
    if yes:
        return
    can_confirm(yes)
    try:
        input("Press Enter when ready (Ctrl-C to stop): ")
    except EOFError:
        raise UserError("cell calibrate hand-eye: stopped (no answer at the terminal)") from None


class EmulatorHand:
    """The simulated operator's hand at the UR emulator's cell: the emulator renders the frames from its own world,
    so the board goes there, through its admin port (`board`), as SimCamera.attach_board puts it in the sim cell's."""

    def __init__(self, camera):
        from sim_drivers.ur_emulator.admin import AdminClient

        self.admin = AdminClient(camera.host, camera.port, camera.timeout)  # connects on its first request

    def _board(self, **kw) -> dict:
        from sim_drivers.ur_emulator.admin import AdminError

        try:
            return self.admin("board", **kw)["board"]
        except AdminError as exc:
            raise UserError(f"the simulated operator could not handle the board at the UR emulator: {exc}") from None

    def attach_board(self, spec, *, T_tool_board=None, T_base_board=None) -> EmulatorHand:
        where = {k: np.asarray(T, float).tolist() for k, T in (("T_tool_board", T_tool_board), ("T_base_board", T_base_board))
                 if T is not None}
        self._board(attach={"squares": [spec.squares_x, spec.squares_y], "square": spec.square, "marker": spec.marker,
                            "dictionary": spec.dictionary, **where})
        return self  # the simulated board: T_base_board() is its true pose

    def T_base_board(self) -> np.ndarray:
        return np.asarray(self._board()["T_base_board"], float)

    def detach_board(self) -> None:
        """The board is taken away (nothing to take where the emulator is gone)."""
        from sim_drivers.ur_emulator.admin import AdminError

        with contextlib.suppress(AdminError):  # called while closing: must not hide the error that brought us here
            self.admin("board", detach=True)
        self.admin.close()


def simulated_hand(camera):
    """Who fixes and removes the board when the cell is simulated: the in-process sim camera itself
    (SimCamera.attach_board), or an EmulatorHand for the UR emulator's camera; None on a real cell (a person)."""
    from sim_drivers.ur_emulator.camera import EmulatorCamera

    if isinstance(camera, EmulatorCamera):
        return EmulatorHand(camera)
    return camera if getattr(camera, "attach_board", None) is not None else None


def place_board(c: HandEyeSession, spec, yes: bool, *, T_tool_board=None, T_base_board=None):
    """The board goes where the method needs it: the simulated operator puts it there (returning the
    simulated board, whose true pose only the simulated operator uses); on a real cell the operator does."""
    hand = simulated_hand(c.hw.camera)
    if isinstance(hand, EmulatorHand):
        return hand.attach_board(spec, T_tool_board=T_tool_board, T_base_board=T_base_board)
    if hand is not None:
        return hand.attach_board(spec.image(), spec.size, T_tool_board=T_tool_board, T_base_board=T_base_board)
    w, h = (v * 1000 for v in spec.size)
    board = (f"the {spec.squares_x} x {spec.squares_y} ChArUco board ({spec.dictionary}, {spec.square * 1000:g} mm "
             f"squares, {spec.marker * 1000:g} mm markers, {w:g} x {h:g} mm)")
    if T_tool_board is not None:
        confirm(f"Fix {board} rigidly to the tool, printed face toward the flange's side, its centre about "
                 f"{np.round(T_tool_board[:3, 3] * 1000 + [w / 2, h / 2, 0]).tolist()} mm from the cup's tip in the "
                 "tool frame (away from the robot's base). The arm will then move through the stations above the bins.",
                 yes)
    else:
        confirm(f"Lay {board} flat on the floor of the empty bin, printed face up, at least 2 cm from its walls. "
                 "The cup will touch its corners.", yes)
    return None


def sim_aim(sim_board, spec, rng):
    """The simulated operator's eye: where the corner truly is, to a human's ~0.3 mm."""
    from kinematics import transform_points

    def aim(corner_id: int, _tip: np.ndarray) -> np.ndarray:
        p = transform_points(sim_board.T_base_board(), spec.corners[corner_id])
        return p[:2] + rng.normal(0.0, SIM_OPERATOR_SD_M, 2)
    return aim


def operator_aim(c: HandEyeSession):
    """The operator centres the cup on the corner by typed jogs (mm, base x and y), Enter when centred."""
    if not sys.stdin.isatty():
        raise UserError("cell calibrate hand-eye --method touch: an operator must centre the cup on each corner at a "
                        "terminal (no terminal here)")

    def aim(corner_id: int, tip: np.ndarray) -> np.ndarray:
        xy = tip[:2].copy()
        while True:
            try:
                line = input(f"corner {corner_id}: cup at x {xy[0] * 1000:.1f} y {xy[1] * 1000:.1f} mm; jog 'dx dy' (mm), "
                             "Enter when centred on the corner: ").strip()
            except EOFError:
                raise UserError("cell calibrate hand-eye: stopped (no answer at the terminal)") from None
            if not line:
                return xy
            try:
                dx, dy = (float(v) / 1000 for v in line.replace(",", " ").split())
            except ValueError:
                print("  two numbers, in mm: e.g. '1.5 -0.5'")
                continue
            if max(abs(dx), abs(dy)) > 0.02:
                print("  at most 20 mm a jog")
                continue
            xy = xy + [dx, dy]
            T = c.arm.tcp_pose().copy()
            T[:2, 3] = xy
            c.arm.move_to(T, min(c.speed, 0.05), c.accel)
    return aim

