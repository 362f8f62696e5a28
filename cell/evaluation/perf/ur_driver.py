"""The UR driver against the UR emulator, through the real ur_rtde client: how long the bring-up and the
basic calls take, and how good the contact label is (FK of the joint angles read when a descent stopped,
against the true surface), at the control frequency the config names.

    python bench/bench_ur_driver.py [--config config/sim_ur.yaml] [--frequency 500] [-n 10] [--pokes 12]

Prints medians (and the worst case for the label error). Real time (time scale 1).

Then whole pokes: the pick loop (`cell.loop.PickLoop`) through the driver against the emulator's bin world,
at the speeds, accelerations, descent speed and seal wait of `--speeds` (config/ur5e_realsense.yaml), timed
by phase: capture (at the camera-clear pose), approach, descent, seal wait, lift and carry (with the
release), in seconds of controller time per poke (time scale 1: wall clock is controller time).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from cell.config import load_config
from cell.evaluation import ROOT
from drivers.base import StopReason
from drivers.ur import build_ur
from kinematics import load_robot, pose_from_xyz_rpy
from sim_drivers.ur_emulator.testing import EmulatorProcess

SEAL_RISE_S = 0.04  # s from the seal to the switch in the label measurements
LABEL_SPEED = 0.03  # m/s of the label descents: config/ur5e_realsense.yaml's descent speed


def timed(fn, n: int) -> float:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=str(ROOT / "config" / "sim_ur.yaml"))
    ap.add_argument("--frequency", type=float, default=None, help="RTDE frequency (default: the config's)")
    ap.add_argument("-n", type=int, default=10, help="descents per surface")
    ap.add_argument("--pokes", type=int, default=12, help="whole pokes timed by phase (0: skip)")
    ap.add_argument("--speeds", default=str(ROOT / "config" / "ur5e_realsense.yaml"),
                    help="config whose safety speeds, descent speed and seal wait the whole pokes use")
    args = ap.parse_args()
    d = yaml.safe_load(Path(args.config).read_text())
    if args.frequency:
        d["arm"]["frequency_hz"] = args.frequency
    tmp = Path(tempfile.mkdtemp())
    d["cell"]["data_dir"] = str(tmp / "data")
    cfg_path = tmp / "cfg.yaml"
    cfg_path.write_text(yaml.safe_dump(d))
    cfg = load_config(cfg_path)
    robot = load_robot(cfg.robot.model, tool_offset=list(cfg.robot.tool_offset))
    top = 0.05
    with EmulatorProcess(cfg_path) as em:
        em.admin("set_world", world={"floor_z": 0.0, "boxes": [{"name": "b", "center": [0.45, -0.2],
                                                               "size": [0.1, 0.1, top]}]})
        arm, grip = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
        t = time.perf_counter()
        arm.connect()
        grip.connect()
        connect_s = time.perf_counter() - t
        try:
            results = measure(arm, grip, em, cfg, robot, top, args.n)
        finally:  # close before the emulator goes: ur_rtde must not outlive its controller
            grip.close()
            arm.close()
    report(cfg, connect_s, *results)
    if args.pokes:
        poke_phases(args.config, args.speeds, args.pokes, tmp)
    return 0


PHASES = ("capture", "approach", "descent", "seal wait", "lift + carry", "other")


def poke_phases(config: str, speeds: str, n: int, tmp: Path) -> None:
    """Seconds per poke by phase, through PickLoop.attempt with the real driver and the emulator's camera."""
    from cell.hardware import build_hardware
    from cell.loop import PickLoop
    from store import Store

    d, fast = yaml.safe_load(Path(config).read_text()), yaml.safe_load(Path(speeds).read_text())
    for key in ("max_speed", "max_acceleration", "max_joint_speed", "max_descent_speed"):
        d["safety"][key] = fast["safety"][key]
    d["policy"]["descent_speed"] = fast["policy"]["descent_speed"]
    d["gripper"]["seal_wait_s"] = fast["gripper"]["seal_wait_s"]
    d["cell"]["data_dir"] = str(tmp / "poke_data")
    d["retrain"]["enabled"] = False
    path = tmp / "pokes.yaml"
    path.write_text(yaml.safe_dump(d))
    cfg = load_config(path)
    spent = {p: [] for p in PHASES}
    with EmulatorProcess(path, world="bins", log=tmp / "emulator_pokes.log"):
        hw = build_hardware(cfg)
        hw.connect()
        try:
            with Store.open(tmp / "poke_data", cell_id=cfg.cell.id) as store:
                loop = PickLoop(cfg, hw, store)
                loop.new_episode("A")
                loop.start_motion()
                clock = {"phase": "other", "t": time.perf_counter(), "done": {p: 0.0 for p in PHASES}}

                def enter(phase):
                    now = time.perf_counter()
                    clock["done"][clock["phase"]] += now - clock["t"]
                    clock["phase"], clock["t"] = phase, now

                def wrap(obj, name, phase, after=None):
                    fn = getattr(obj, name)

                    def timed_call(*a, **k):
                        enter(phase)
                        try:
                            return fn(*a, **k)
                        finally:
                            enter(after or "other")
                    setattr(obj, name, timed_call)

                wrap(loop, "capture", "capture")
                wrap(loop.arm, "descend_until_contact", "descent", after="lift + carry")
                wrap(hw.gripper, "wait_seal", "seal wait", after="lift + carry")
                orig_poke = loop._poke

                def poke(grasp):
                    enter("approach")
                    try:
                        return orig_poke(grasp)
                    finally:
                        enter("other")
                loop._poke = poke
                done = 0
                while done < n:
                    clock["done"] = {p: 0.0 for p in PHASES}
                    enter("other")
                    if loop.attempt() is None:  # a swap: not a poke
                        continue
                    enter("other")
                    for p in PHASES:
                        spent[p].append(clock["done"][p])
                    done += 1
                loop.close()
        finally:
            hw.close()
    total = [sum(spent[p][i] for p in PHASES) for i in range(n)]
    print(f"whole pokes at {Path(speeds).name}'s speeds (tool {cfg.safety.max_speed} m/s, {cfg.safety.max_acceleration} "
          f"m/s^2; descent {cfg.policy.descent_speed} m/s; seal wait {cfg.gripper.seal_wait_s} s), n={n}:")
    print("  " + "  ".join(f"{p} {statistics.median(spent[p]):.2f}" for p in PHASES)
          + f"  = {statistics.median(total):.2f} s per poke (medians; total median of sums)")


def measure(arm, grip, em, cfg, robot, top, n):
    speed = LABEL_SPEED
    r = arm.connection.receive
    read_s = timed(r.getActualQ, 200)
    tcp_s = timed(arm.tcp_pose, 200)
    blocking_s = timed(lambda: arm.connection.control.setTcp(list(cfg.robot.tool_offset)), 20)
    valve_s = timed(lambda: (grip.vacuum_on(), grip.vacuum_off()), 10) / 2
    start = pose_from_xyz_rpy([0.45, -0.2, 0.15], [np.pi, 0, 0])
    # A seal stop needs a switch faster than the cup takes to bottom out (4 mm at the descent speed); the
    # emulator's vacuum rise is set to SEAL_RISE_S for these, and a force threshold the seal beats.
    em.admin("set", vacuum_rise_s=SEAL_RISE_S)
    errors = {f"seal (box top), {SEAL_RISE_S * 1000:.0f} ms switch": [],
              f"seal (box top), back-dated {SEAL_RISE_S * 1000:.0f} ms": [], "force (floor)": []}
    cases = [(label, x, surface, latency, threshold) for (label, x, surface, latency, threshold) in (
        (list(errors)[0], 0.45, top, 0.0, 40.0), (list(errors)[1], 0.45, top, SEAL_RISE_S, 40.0),
        ("force (floor)", 0.33, 0.0, 0.0, cfg.policy.force_threshold))]
    for label, x, surface, latency, threshold in cases:
        grip.seal_latency_s = latency
        for _ in range(n):
            start[0, 3] = x
            arm.move_to(start, 1.0, 3.0)
            grip.vacuum_on()
            res = arm.descend_until_contact(speed, 0.2, threshold, grip)
            want = StopReason.VACUUM_SEAL if surface > 0 else StopReason.FORCE
            assert res.reason == want, res.reason
            errors[label].append(surface - robot.fk(res.q)[2, 3])
            grip.vacuum_off()
            em.admin("reset", world={"floor_z": 0.0, "boxes": [{"name": "b", "center": [0.45, -0.2],
                                                               "size": [0.1, 0.1, top]}]})
            time.sleep(0.02)
    grip.seal_latency_s = 0.0
    return read_s, tcp_s, blocking_s, valve_s, errors


def report(cfg, connect_s, read_s, tcp_s, blocking_s, valve_s, errors):
    speed = LABEL_SPEED
    f = cfg.arm.frequency_hz
    print(f"UR driver vs emulator, RTDE at {f:g} Hz, descent {speed} m/s, "
          f"force threshold {cfg.policy.force_threshold} N")
    print(f"  connect (dashboard, receive, control + script upload, IO, setTcp): {connect_s * 1000:.0f} ms")
    print(f"  getActualQ: {read_s * 1e6:.0f} us   tcp_pose(): {tcp_s * 1e6:.0f} us (median)")
    print(f"  a blocking control command (setTcp, ready/done handshake): {blocking_s * 1000:.1f} ms (median)")
    print(f"  valve switch, verified on the output bits: {valve_s * 1000:.1f} ms (median)")
    for label, e in errors.items():
        e = np.asarray(e) * 1000
        print(f"  label depth below the true surface, {label}: median {np.median(e):.2f} mm, max {e.max():.2f} mm "
              f"(cup compression {cfg.gripper.compression * 1000:.0f} mm, the cup seals at half of it; n={len(e)})")


if __name__ == "__main__":
    sys.exit(main())
