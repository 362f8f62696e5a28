"""`cell arm calibration`: read the robot's own kinematic calibration from its controller and write the
calibration.conf that `robot.calibration` takes, as the UR ROS 2 driver's calibration tool does.

A UR arm leaves the factory with measured DH parameters. Host FK that uses the nominal ones is off by
millimetres at the tooltip, and so is every label. The controller sends the measured parameters on its
primary interface (drivers/ur_primary.py). This command prints how far the nominal model's tooltip is
from the calibrated one at the arm's current joints, and writes the file. It moves nothing and
uploads nothing.
"""

from __future__ import annotations

import datetime
import os
from pathlib import Path

import numpy as np

from cell.config import load_config
from cell.errors import UserError


def fk_gap_mm(robot_a, robot_b, q) -> float:
    """How far apart two robot models put the tooltip at joints q (mm)."""
    return float(np.linalg.norm(robot_a.fk(q)[:3, 3] - robot_b.fk(q)[:3, 3]) * 1000.0)


def _arm_calibration(args) -> int:
    cfg = load_config(args.config)
    if cfg.arm.kind != "ur":
        raise UserError(f"{args.config}: arm.kind is {cfg.arm.kind!r}; `cell arm calibration` reads a UR controller")
    from drivers.base import DriverError
    from drivers.ur_primary import PRIMARY_PORT, read_kinematics
    from kinematics import calibration_deltas, format_ur_calibration, load_robot
    from store import atomic_write_bytes

    out = Path(args.out).expanduser() if args.out else (Path(cfg.robot.calibration).expanduser()
                                                         if cfg.robot.calibration else None)
    if out is None:
        raise UserError(f"{args.config}: name the file to write with --out (robot.calibration is not set)", status=2)
    if out.exists() and not args.force:
        raise UserError(f"{out} exists; pass --force to replace it (it is replaced atomically)", status=2)
    try:
        kin = read_kinematics(cfg.arm.host, args.port, timeout=args.timeout)
    except DriverError as exc:
        raise UserError(f"{exc} (is {cfg.arm.host}:{args.port or PRIMARY_PORT} a UR controller's primary "
                        "interface?)") from None
    model = cfg.robot.model.lower()
    try:
        deltas = calibration_deltas(model, kin.theta, kin.a, kin.d, kin.alpha)
    except KeyError:
        raise UserError(f"{args.config}: robot.model {cfg.robot.model!r} is a URDF; the controller's DH "
                        "calibration applies to the built-in UR models only", status=2) from None
    nominal = load_robot(model, tool_offset=list(cfg.robot.tool_offset))
    calibrated = load_robot(model, tool_offset=list(cfg.robot.tool_offset), calibration=deltas)
    big = {k: float(np.max(np.abs(v))) for k, v in deltas.items()}
    print(f"controller {cfg.arm.host}: calibration status {kin.calibration_status}, joint checksums "
          f"{list(kin.checksum)}")
    print("largest deltas: " + ", ".join(f"{k} {v:.3g}" for k, v in big.items()))
    q_home = np.asarray(cfg.arm.home_q, float)
    print(f"tooltip moves {fk_gap_mm(nominal, calibrated, q_home):.2f} mm at arm.home_q with the calibration")
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    text = format_ur_calibration(deltas, f"read from the UR controller at {cfg.arm.host} by `cell arm calibration` "
                                         f"on {stamp}")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, text.encode())
    os.chmod(out, 0o644)
    print(f"wrote {out}")
    if not cfg.robot.calibration or Path(cfg.robot.calibration).expanduser().resolve() != out.resolve():
        print(f"set robot.calibration: {out} in {args.config} to use it")
    return 0


def register(arm_sub) -> None:
    c = arm_sub.add_parser("calibration", help="read the arm's kinematic calibration from the controller and write "
                                               "the calibration.conf robot.calibration takes; moves nothing")
    c.add_argument("--config", required=True, help="cell config naming the arm (arm.kind ur)")
    c.add_argument("--out", help="file to write (default: robot.calibration of the config)")
    c.add_argument("--force", action="store_true", help="replace the file if it exists")
    c.add_argument("--port", type=int, default=30001, help="the controller's primary interface port (30001)")
    c.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the kinematics data")
    c.set_defaults(func=_arm_calibration)
