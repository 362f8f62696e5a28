"""Controller overhead per pick with drivers that answer instantly, and the store's write rate.

Overhead = wall time of `PickLoop.attempt()` minus the time spent inside driver calls, so it is what the
controller itself costs (policy, safety checks, FK, labels, store write). Targets: overhead <= 5 ms
(median), store >= 100 records/s at 128x128 and >= 20 at 512x512.
Run: python3 bench/loop.py [--picks 300]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
import yaml

from cell.config import parse_config
from cell.evaluation import ROOT
from cell.hardware import Hardware
from cell.loop import PickLoop
from kinematics import build_robot
from sim_drivers.build import build_instant_cell
from store import Store


class Timed:
    """Proxy that adds the time spent in every method call of `obj` to a shared counter."""

    def __init__(self, obj, clock: list):
        self._obj, self._clock = obj, clock

    def __getattr__(self, name):
        attr = getattr(self._obj, name)
        if not callable(attr):
            return attr

        def timed(*a, **k):
            t = time.perf_counter()
            try:
                return attr(*a, **k)
            finally:
                self._clock[0] += time.perf_counter() - t
        return timed


def overhead(picks: int) -> tuple[float, float, float]:
    d = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())
    for s in ("camera", "arm", "gripper"):
        d[s]["kind"] = "instant"
    cfg = parse_config(d)
    robot = build_robot(cfg.robot)
    cam, arm, grip, reset = build_instant_cell(cfg, robot, n_items=40)
    clock = [0.0]
    grip_t = Timed(grip, clock)
    hw = Hardware(Timed(cam, clock), Timed(arm, clock), grip_t, reset)
    arm.held = None
    with tempfile.TemporaryDirectory() as tmp, Store.open(tmp, cell_id="bench") as store:
        loop = PickLoop(cfg, hw, store, robot=robot)
        loop.park()
        totals, ctrl = [], []
        while len(totals) < picks:
            clock[0] = 0.0
            t = time.perf_counter()
            rec = loop.attempt()
            dt = time.perf_counter() - t
            if rec is None:  # a bin swap, not a pick
                continue
            totals.append(dt)
            ctrl.append(dt - clock[0])
            if len(totals) % 50 == 0:
                reset("A" if loop.state.pick_bin == "A" else "B", seed=len(totals))
        loop.close()
    return statistics.median(ctrl) * 1e3, statistics.median(totals) * 1e3, float(np.percentile(ctrl, 95)) * 1e3


def store_rate(size: int, n: int) -> float:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.0, (size, size)).astype(np.float32)
    meta = dict(episode=0, bin="A", intrinsics={"width": size}, T_base_cam=np.eye(4), y=1, reason="vacuum_seal",
                q=np.zeros(6), contact=np.zeros(3), g_u=1.0, g_v=2.0, z=0.1, z_cam=0.8)
    with tempfile.TemporaryDirectory(dir=ROOT) as tmp, Store.open(tmp, cell_id="bench") as store:
        t = time.perf_counter()
        for _ in range(n):
            store.append(dict(meta), rgb, depth, gt_depth=depth, gt_seg=np.zeros((size, size), np.int16))
        return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--picks", type=int, default=300)
    args = ap.parse_args()
    med, total, p95 = overhead(args.picks)
    print(f"controller overhead per pick: median {med:.2f} ms (p95 {p95:.2f} ms; whole attempt with instant "
          f"drivers {total:.2f} ms) over {args.picks} picks   target <= 5 ms")
    for size, n, target in ((128, 300, 100), (512, 60, 20)):
        rates = [store_rate(size, n) for _ in range(3)]
        print(f"store write {size}x{size} (rgb, depth, gt depth, gt segmentation): median {statistics.median(rates):.0f} "
              f"records/s of 3 runs   target >= {target}")


if __name__ == "__main__":
    main()
