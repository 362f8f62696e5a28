"""`cell arm check` (connect to the configured arm, print its state, check it can run the cell, move
nothing), `cell arm power-on` (power on and release the brakes after a person confirms) and `cell
ur-emulator` (a UR controller emulator in the foreground, for running the real UR driver without a robot)."""

from __future__ import annotations

import logging

import numpy as np

from cell.cli.commands import arm_calibration
from cell.config import load_config
from cell.errors import UserError

INSTALLATION_TCP_TOL = 5e-4  # m / rad: the pendant shows the TCP to 0.1 mm and 0.001 rad
FK_TOL_MM = 0.1  # host FK against the controller's: a calibrated model agrees to micrometres, a nominal one is mm off


def _fmt(v, digits: int = 4) -> str:
    return "[" + ", ".join(f"{x:+.{digits}f}" for x in np.asarray(v, float).ravel()) + "]"


def _arm_check(args) -> int:
    cfg = load_config(args.config)
    if cfg.arm.kind != "ur":
        raise UserError(f"{args.config}: arm.kind is {cfg.arm.kind!r}; `cell arm check` talks to a real arm (kind ur)")
    from drivers.base import DriverError
    from drivers.ur import URArm
    from drivers.ur_connection import matrix_to_pose
    from drivers.ur_gripper import URGripper
    from kinematics import build_robot

    # dashboard + receive only: nothing moves (the installation TCP check below starts the control script
    # for a moment when nothing else runs on the controller)
    arm = URArm.from_config(cfg.arm, cfg.robot.tool_offset, read_only=True, robot_model=cfg.robot.model)
    try:
        gripper = URGripper.from_config(cfg.gripper, arm=arm) if cfg.gripper.kind == "ur" else None
    except ValueError as exc:  # wiring the controller cannot have (e.g. tool output 3)
        raise UserError(f"{args.config}: {exc}", status=2) from None
    try:
        arm.connect()
    except DriverError as exc:
        raise UserError(str(exc)) from None
    try:
        robot = build_robot(cfg.robot)
        q = arm.joint_positions()
        T = arm.tcp_pose()
        wrench = arm.tcp_force()
        print(f"arm: UR at {cfg.arm.host} ({arm.state()})")
        print(f"joint positions (rad): {_fmt(q)}")
        rotvec = matrix_to_pose(T)[3:]  # UR's rotation vector of the pose the arm reports
        print(f"TCP pose, controller (m): {_fmt(T[:3, 3])}  rotation vector {_fmt(rotvec)}")
        fk = robot.fk(q)[:3, 3]
        print(f"tooltip by FK ({cfg.robot.model}, tool offset {list(cfg.robot.tool_offset)}): {_fmt(fk)}")
        gap = float(np.linalg.norm(fk - T[:3, 3]))
        if gap > 1e-3:
            print(f"  note: the controller's TCP is {gap * 1000:.1f} mm from robot.tool_offset's tooltip; the driver "
                  "sets the TCP when it connects to move (a large gap otherwise means a wrong tool offset or model)")
        print(f"protective stop: {'yes' if arm.is_protective_stopped() else 'no'} (safety mode {arm.safety_mode()})")
        print(f"TCP force (N, N m): {_fmt(wrench, 2)}  |F| = {np.linalg.norm(wrench[:3]):.2f} N")
        if gripper is not None:
            src = (f"analog input {cfg.gripper.vacuum_analog_input}" if cfg.gripper.vacuum_analog_input is not None
                   else f"{'tool' if cfg.gripper.tool_input else 'standard'} digital input {cfg.gripper.vacuum_input}")
            seal, valve = ("yes" if gripper.has_seal() else "no"), ("open" if gripper.valve_open() else "closed")
            print(f"vacuum: {gripper.vacuum_level():.2f} of full, seal {seal} ({src}); valve {valve}")
        failures = _controller_checks(cfg, arm)
    finally:
        arm.close()
    if failures:
        raise UserError("\n".join(f"cell arm check FAILED: {f}" for f in failures))
    return 0


def _controller_checks(cfg, arm) -> list[str]:
    """What must hold before the cell may run: the robot model, remote control, the arm ready, and the
    installation's TCP equal to robot.tool_offset (a program starts with the installation's TCP, and the
    controller's safety limits use it). Returns one line per failure."""
    from drivers.base import DriverError
    from drivers.ur_connection import URConnection

    c = arm.connection
    failures = []
    mismatch = c.model_mismatch()
    print(f"robot model: {str(c.dash('getRobotModel')).strip()} (robot.model {cfg.robot.model})")
    if mismatch:
        failures.append(mismatch)
    remote = c.in_remote_control()
    print(f"remote control: {'on' if remote else 'off (local mode)'}")
    why = c.readiness()
    running = c.receive.getRuntimeState() == 2  # PLAYING: someone's program (the cell?) owns the arm
    if not remote:
        failures.append(c._remote_message())
    if why is not None:
        failures.append(f"UR controller at {c.host}: {why}")
    if not remote or why is not None:
        failures.append("installation TCP not read: it needs remote control and a running arm")
        return failures
    if running:
        failures.append("installation TCP not read: a program is running on the controller (the cell?); stop it "
                        "and run `cell arm check` again")
        return failures
    # The installation TCP: getTCPOffset of a freshly started control script, before anything sets one (a
    # program starts with the installation's TCP); the script is stopped again at once, nothing moves.
    a = cfg.arm
    probe = URConnection(a.host, a.frequency_hz, 0, control=True, upper_range=a.use_upper_range_registers)
    try:
        probe.open()
        tcp = probe.installation_tcp
        fk_gap = _fk_gap_mm(cfg, probe, np.asarray(c.receive.getActualQ(), float))
    except DriverError as exc:
        failures.append(f"installation TCP not read: {exc}")
        return failures
    finally:
        probe.close()
    print(f"host FK vs the controller's getForwardKinematics at the current joints: {fk_gap:.3f} mm")
    if fk_gap > FK_TOL_MM:
        failures.append(f"host FK is {fk_gap:.2f} mm off the controller's own: the arm's kinematic calibration is not "
                        "the one robot.calibration names; run `cell arm calibration` and set robot.calibration")
    want = [float(v) for v in cfg.robot.tool_offset]
    print(f"installation TCP (getTCPOffset of a fresh program): {_fmt(tcp)}")
    gap = float(np.max(np.abs(np.subtract(tcp, want))))
    if gap > INSTALLATION_TCP_TOL:
        failures.append(f"the installation's TCP {_fmt(tcp)} is not robot.tool_offset {_fmt(want)}: every program "
                        "starts with it (and the controller's safety limits use it); set the installation's TCP to "
                        "robot.tool_offset on the pendant (Installation > General > TCP), or fix robot.tool_offset")
    return failures


def _fk_gap_mm(cfg, conn, q) -> float:
    """Host FK (robot.model, robot.calibration, robot.tool_offset) against the controller's own FK of the
    same joints and tool, in mm at the tooltip: a wrong or missing calibration shows here."""
    from kinematics import build_robot

    tool = [float(v) for v in cfg.robot.tool_offset]
    theirs = np.asarray(conn.call("getForwardKinematics", conn.control.getForwardKinematics, list(q), tool), float)
    return float(np.linalg.norm(build_robot(cfg.robot).fk(q)[:3, 3] - theirs[:3]) * 1000.0)


def _arm_power_on(args) -> int:
    """Power the arm on and release its brakes, after a person at the terminal says so (`--yes` for scripts)."""
    import sys

    cfg = load_config(args.config)
    if cfg.arm.kind != "ur":
        raise UserError(f"{args.config}: arm.kind is {cfg.arm.kind!r}; `cell arm power-on` talks to a real arm (kind ur)")
    if not args.yes and not sys.stdin.isatty():
        raise UserError("cell arm power-on: no terminal to confirm on (releasing the brakes can move the arm); "
                        "run it at a terminal, or pass --yes from a script that has made sure the arm is clear",
                        status=2)
    from drivers.base import DriverError
    from drivers.ur import URArm

    arm = URArm.from_config(cfg.arm, cfg.robot.tool_offset, read_only=True, robot_model=cfg.robot.model)
    try:
        arm.connect()
    except DriverError as exc:
        raise UserError(str(exc)) from None
    try:
        c = arm.connection
        print(f"arm: UR at {cfg.arm.host} ({arm.state()})")
        if c.readiness() is None:
            print("the arm is already powered on with its brakes released; nothing to do")
            return 0
        if not args.yes:
            print(f"Power on the arm at {cfg.arm.host} and release its brakes? The joints can move a little as the "
                  "brakes let go: make sure nobody and nothing is in the arm's reach.", flush=True)
            try:
                answer = input("Type yes to go on: ")
            except EOFError:
                answer = ""
            if answer.strip().lower() != "yes":
                print("not confirmed: nothing done")
                return 1
        try:
            done = arm.power_on()
        except DriverError as exc:
            raise UserError(str(exc)) from None
        print(f"{done}: {arm.state()}")
    finally:
        arm.close()
    return 0


def _ur_emulator(args) -> int:
    from sim_drivers.build import build_emulator
    from sim_drivers.ur_emulator.app import run_foreground
    from sim_drivers.ur_emulator.server import EmulatorError

    logging.basicConfig(level=getattr(logging, args.log_level.upper()), format="%(asctime)s %(name)s: %(message)s")
    from sim_drivers.ur_emulator.app import set_controller

    cfg = load_config(args.config) if args.config else None
    try:
        if args.arm_calibration and cfg is None:
            raise UserError("cell ur-emulator: --arm-calibration needs --config (the robot model)", status=2)
        try:
            em = build_emulator(cfg, args.host, holdoff=args.holdoff, time_scale=args.time_scale, world=args.world,
                                arm_calibration=args.arm_calibration)
        except (OSError, ValueError) as exc:  # an unreadable or malformed --arm-calibration file
            raise UserError(f"cell ur-emulator: --arm-calibration: {exc}", status=2) from None
        # The installation and the controller's state: a fresh installation by default (TCP at the flange, no
        # payload) while the tool of the config really hangs on the flange (arm.payload_kg of a ur arm).
        tool_mass = getattr(cfg.arm, "payload_kg", 0.0) if cfg is not None else 0.0
        opts = {"installation_tcp": args.installation_tcp, "installation_payload_kg": args.installation_payload,
                "tool_mass": tool_mass if args.tool_mass is None else args.tool_mass,
                "remote_control": not args.local_mode, "fieldbus_registers": args.fieldbus_registers}
        if args.robot_model:
            opts["robot_model"] = args.robot_model
        if args.powered_off:
            opts["robot_mode"] = "POWER_OFF"
        try:
            set_controller(em.controller, opts)
        except ValueError as exc:
            raise UserError(f"cell ur-emulator: {exc}", status=2) from None
        run_foreground(em)
    except EmulatorError as exc:
        raise UserError(str(exc), status=2) from None
    return 0


def register(sub) -> None:
    p = sub.add_parser("arm", help="bring-up commands for the arm")
    arm_sub = p.add_subparsers(dest="arm_command", metavar="SUBCOMMAND", required=True)
    c = arm_sub.add_parser("check", help="connect to the arm and print its state; moves nothing")
    c.add_argument("--config", required=True, help="cell config naming the arm (arm.kind ur)")
    c.set_defaults(func=_arm_check)
    pw = arm_sub.add_parser("power-on", help="power the arm on and release its brakes, after you confirm")
    pw.add_argument("--config", required=True, help="cell config naming the arm (arm.kind ur)")
    pw.add_argument("--yes", action="store_true", help="do not ask (for scripts that made sure the arm is clear)")
    pw.set_defaults(func=_arm_power_on)
    arm_calibration.register(arm_sub)

    e = sub.add_parser("ur-emulator",
                       help="run a UR controller emulator (RTDE, dashboard, script ports) in the foreground")
    e.add_argument("--host", default="127.0.0.1", help="loopback address to listen on (default 127.0.0.1)")
    e.add_argument("--config", help="cell config: robot model, tool, vacuum wiring, bins and home pose")
    e.add_argument("--holdoff", type=float, default=None,
                   help="seconds before a protective stop may be unlocked (default: arm.protective_stop_holdoff_s, 5)")
    e.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per wall-clock second")
    e.add_argument("--world", choices=("flat", "bins"), default="flat",
                   help="flat: the bin floor as a plane (boxes set over the admin port); bins: the MuJoCo bin world")
    e.add_argument("--arm-calibration", metavar="FILE",
                   help="the emulated arm's own calibration.conf (its factory calibration, served on the primary "
                        "interface port 30001); default: the config's robot.calibration")
    e.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    e.add_argument("--installation-tcp", type=float, nargs=6, default=[0.0] * 6, metavar=("X", "Y", "Z", "RX", "RY", "RZ"),
                   help="the installation's TCP every program starts with (default: the flange, 0 0 0 0 0 0)")
    e.add_argument("--installation-payload", type=float, default=0.0, metavar="KG",
                   help="the installation's payload every program starts with (default 0 kg)")
    e.add_argument("--tool-mass", type=float, default=None, metavar="KG",
                   help="mass really on the flange (default: the config's arm.payload_kg, else 0)")
    e.add_argument("--local-mode", action="store_true",
                   help="remote control off: uploaded scripts are ignored, dashboard actions refused")
    e.add_argument("--robot-model", help="what the dashboard's `get robot model` answers (default: robot.model's)")
    e.add_argument("--fieldbus-registers", action="store_true",
                   help="a fieldbus holds RTDE input registers 0-23 (their setup answers IN_USE)")
    e.add_argument("--powered-off", action="store_true", help="start with the arm powered off (robot mode POWER_OFF)")
    e.set_defaults(func=_ur_emulator)
