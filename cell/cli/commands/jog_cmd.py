"""`cell jog`: small Cartesian steps of the tool, each one checked by SafeArm like every motion of the cell.

Argument mode (scripts): one step by `--dx --dy --dz` (m, base frame) and `--drz` (deg, about the base's z
axis through the tooltip), then the tooltip is printed. Keys mode (a terminal; the default there when no
step is given): w/s step +x/-x, a/d +y/-y, r/f +z/-z, z/c turn +/- about z, +/- double or halve the step,
q quits; the tooltip is printed after each step. A step that would leave the workspace, or go below the
rims outside a bin, is refused with one line and nothing moves.
"""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

from cell.config import load_config
from cell.errors import UserError

STEP = 0.005  # m a key moves the tool
STEP_DEG = 5.0  # deg a key turns it
JOG_SPEED = 0.05  # m/s (at most safety.max_speed)
KEYS = {"w": (1, 0, 0, 0), "s": (-1, 0, 0, 0), "a": (0, 1, 0, 0), "d": (0, -1, 0, 0), "r": (0, 0, 1, 0),
        "f": (0, 0, -1, 0), "z": (0, 0, 0, 1), "c": (0, 0, 0, -1)}


def register(sub) -> None:
    p = sub.add_parser("jog", help="small Cartesian steps of the tool (keys on a terminal, or one step by arguments)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="config/sim.yaml")
    for axis in "xyz":
        p.add_argument(f"--d{axis}", type=float, default=0.0, metavar="M", help=f"one step along base {axis} (m)")
    p.add_argument("--drz", type=float, default=0.0, metavar="DEG", help="one turn about base z through the tooltip (deg)")
    p.add_argument("--step", type=float, default=STEP, metavar="M", help=f"keys: the step (default {STEP} m)")
    p.add_argument("--step-deg", type=float, default=STEP_DEG, metavar="DEG", help=f"keys: the turn (default {STEP_DEG} deg)")
    p.add_argument("--speed", type=float, default=JOG_SPEED, metavar="M/S", help=f"tool speed (default {JOG_SPEED} m/s)")
    p.add_argument("--keys", action="store_true", help="interactive keys mode (needs a terminal)")
    p.set_defaults(func=_jog)


def stepped(T: np.ndarray, dx: float, dy: float, dz: float, drz_deg: float) -> np.ndarray:
    """The tool pose `T` moved by (dx, dy, dz) in base and turned by `drz_deg` about base z through its tip."""
    from kinematics.transforms import rot_z

    out = T.copy()
    out[:3, 3] += (dx, dy, dz)
    out[:3, :3] = rot_z(np.radians(drz_deg)) @ T[:3, :3]
    return out


def jog_once(s, dx: float, dy: float, dz: float, drz_deg: float, speed: float) -> np.ndarray:
    """One step through SafeArm (which refuses it, SafetyViolation, before anything moves); the new TCP."""
    s.arm.move_to(stepped(s.tcp(), dx, dy, dz, drz_deg), min(speed, s.cfg.safety.max_speed), s.accel)
    return s.tcp()


def _show(T: np.ndarray) -> str:
    from cell.bringup.session import fmt

    yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
    return f"tooltip {fmt(T[:3, 3])} m, tool yaw {yaw:+.2f} deg"


@contextlib.contextmanager
def _raw_keys():
    """Single key presses from the terminal, without Enter (cbreak mode, restored afterwards)."""
    import termios
    import tty

    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    tty.setcbreak(fd)
    try:
        yield lambda: os.read(fd, 1).decode(errors="replace")
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def jog_keys(s, read_key, step: float, step_deg: float, speed: float) -> None:
    from drivers.base import SafetyViolation

    print("keys: w/s +x/-x, a/d +y/-y, r/f +z/-z, z/c turn +/-, +/- step x2 / /2, q quits")
    print(_show(s.tcp()), flush=True)
    while True:
        k = read_key()
        if k in ("q", "", "\x03", "\x04"):
            return
        if k in ("+", "-"):
            step, step_deg = (step * 2, step_deg * 2) if k == "+" else (step / 2, step_deg / 2)
            print(f"step {step * 1000:.2f} mm, turn {step_deg:.2f} deg", flush=True)
            continue
        if k not in KEYS:
            continue
        ux, uy, uz, ur = KEYS[k]
        try:
            T = jog_once(s, ux * step, uy * step, uz * step, ur * step_deg, speed)
        except SafetyViolation as exc:
            print(f"refused: {exc}", flush=True)  # nothing moved; the next key may go elsewhere
            continue
        print(_show(T), flush=True)


def _jog(args) -> int:
    from cell.bringup.session import open_session

    cfg = load_config(args.config)
    one = (args.dx, args.dy, args.dz, args.drz)
    keys = args.keys or not any(one)
    if keys and not sys.stdin.isatty():
        raise UserError("jog: keys mode needs a terminal; from a script give the step (--dx/--dy/--dz/--drz)", status=2)
    if keys and any(one):
        raise UserError("jog: --keys takes its steps from the keys; give --dx/--dy/--dz/--drz without it", status=2)
    with open_session(cfg, "jog") as s:
        if keys:
            with _raw_keys() as read_key:
                jog_keys(s, read_key, args.step, args.step_deg, args.speed)
            return 0
        print(f"from {_show(s.tcp())}")
        print(f"to   {_show(jog_once(s, *one, args.speed))}")
    return 0
