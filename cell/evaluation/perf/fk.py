"""Microseconds per tooltip FK call from Python: Pinocchio model vs the numpy DH chain.

Run: python bench/fk.py [--model ur5e] [--batches 20] [--calls 2000]
Reports the median over batches (robust to scheduler noise) and the ratio; the loop's
budget for one FK call is 5 us.
"""
import argparse
import statistics
import sys
import time

import numpy as np

from kinematics import UR_DH, dh_fk, load_robot

TARGET_US = 5.0


def per_call_us(fn, qs, batches: int) -> float:
    times = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for q in qs:
            fn(q)
        times.append((time.perf_counter() - t0) / len(qs) * 1e6)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="ur5e", choices=sorted(UR_DH))
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args()

    robot = load_robot(args.model, tool_offset=[0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
    tool = robot.T_flange_tool
    params = UR_DH[args.model]
    qs = list(np.random.default_rng(0).uniform(robot.lower, robot.upper, (args.calls, robot.nq)))
    worst = max(np.abs(robot.fk(q) - dh_fk(q, params, tool)).max() for q in qs[:200])

    for fn in (robot.fk, lambda q: dh_fk(q, params, tool)):  # warm up caches / allocator
        per_call_us(fn, qs[:200], 1)
    pin_us = per_call_us(robot.fk, qs, args.batches)
    z_us = per_call_us(robot.tooltip_z, qs, args.batches)
    dh_us = per_call_us(lambda q: dh_fk(q, params, tool), qs, args.batches)

    print(f"model {args.model}, {args.batches} batches x {args.calls} calls, median per call:")
    print(f"  pinocchio RobotModel.fk        {pin_us:7.2f} us")
    print(f"  pinocchio RobotModel.tooltip_z {z_us:7.2f} us")
    print(f"  numpy dh_fk                    {dh_us:7.2f} us")
    print(f"  ratio dh_fk / fk               {dh_us / pin_us:7.1f} x")
    print(f"  max |fk - dh_fk|               {worst:.1e}")
    ok = pin_us <= TARGET_US
    print(f"  target fk <= {TARGET_US:.0f} us: {'met' if ok else 'MISSED'}")
    return 0  # a benchmark reports; it does not gate


if __name__ == "__main__":
    sys.exit(main())
