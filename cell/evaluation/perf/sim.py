"""Benchmark and sensor figures of the simulated cell.

    python bench/sim.py                 # median times: poke cycle at 128x128 and 512x512, scene reset
    python bench/sim.py --rmse          # raw-sensor depth RMSE at grasp points, per item set and class

A poke cycle is what the loop does per attempt: capture a frame, move above the target, descend until
contact, and (on a seal) the pick physics: lift (the pile settles), carry to the other bin, release
(the item falls and settles). Target: <= 0.3 s per poke at 128x128.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import numpy as np

from cell.config import load_config
from cell.evaluation import ROOT
from sim_drivers import scripted
from sim_drivers.build import build_sim_cell

SETS = {"consumer": "config/items/consumer.yaml", "adversarial": "config/items/adversarial.yaml"}
CLASSES = ("diffuse", "shiny", "transparent", "mirror")


def _cfg(config: str, items: str | None = None, seed: int = 0):
    over = {"sim.seed": seed}
    if items:
        over["sim.items"] = [str(ROOT / SETS[items])]
    return load_config(config, over)


def bench_pokes(config: str, size: int, n: int) -> dict[str, float]:
    cell = build_sim_cell(_cfg(config), size, size)
    rng = np.random.default_rng(0)
    t = {"capture": [], "contact": [], "pick": [], "cycle": []}
    for _k in range(n):
        if not cell.world.items_in_bin("A"):
            cell.reset_bins("A")
        # The target (the oracle's choice, so that many pokes seal) is picked outside the timing.
        spots = [scripted.best_spot(cell, it.index, rng, tries=8) for it in cell.world.items_in_bin("A")]
        xy = min(spots, key=lambda s: s[1])[0] if rng.random() < 0.7 else spots[int(rng.integers(len(spots)))][0]
        c0 = time.perf_counter()
        cell.camera.read()
        c1 = time.perf_counter()
        scripted.poke(cell, xy)
        c2 = time.perf_counter()
        sealed = cell.gripper.has_seal()
        T = cell.arm.tcp_pose()
        z0 = scripted.safe_height(cell)
        arm, cfg = cell.arm, cell.config
        arm.move_to(scripted.tool_pose([T[0, 3], T[1, 3], z0]), cfg.safety.max_speed, cfg.safety.max_acceleration)
        if sealed:
            c, _ = cell.world.bin_box("B")
            arm.move_to(scripted.tool_pose([c[0], c[1], z0]), cfg.safety.max_speed, cfg.safety.max_acceleration)
        cell.gripper.vacuum_off()
        c3 = time.perf_counter()
        t["capture"].append(c1 - c0)
        t["contact"].append(c2 - c1)
        if sealed:
            t["pick"].append(c3 - c2)
        t["cycle"].append(c3 - c0)
    return {k: statistics.median(v) if v else float("nan") for k, v in t.items()}


def bench_reset(config: str, n: int) -> float:
    cell = build_sim_cell(_cfg(config))
    times = []
    for k in range(n):
        t0 = time.perf_counter()
        cell.reset_bins("A" if k % 2 else "B")
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def sensor_rmse(config: str, items: str, scenes: int, pokes: int, seed: int = 0) -> dict:
    """Raw sensor depth vs the true surface depth at random grasp points (item pixels in the pick bin),
    over `scenes` fresh piles. Holes count in `holes`, not in the RMSE."""
    cell = build_sim_cell(_cfg(config, items, seed))
    rng = np.random.default_rng(seed)
    err = {c: [] for c in CLASSES}
    holes = {c: 0 for c in CLASSES}
    for s in range(scenes):
        if s:
            cell.reset_bins("A")
        f = cell.camera.read()
        seg, zt, opt = f.ground_truth["segmentation"], f.ground_truth["depth"], f.ground_truth["optical_class"]
        in_a = {it.index for it in cell.world.items_in_bin("A")}
        v, u = np.nonzero(np.isin(seg, list(in_a)))
        pick = rng.choice(len(u), size=min(pokes, len(u)), replace=False)
        for k in pick:
            c = CLASSES[opt[v[k], u[k]]]
            d = f.depth[v[k], u[k]]
            if np.isfinite(d):
                err[c].append(float(d - zt[v[k], u[k]]))
            else:
                holes[c] += 1
    out = {}
    for c in CLASSES + ("all",):
        e = np.array(sum(err.values(), []) if c == "all" else err[c])
        h = sum(holes.values()) if c == "all" else holes[c]
        if len(e) + h:
            out[c] = (len(e) + h, float(np.sqrt(np.mean(e**2))) if len(e) else float("nan"),
                      float(np.median(np.abs(e))) if len(e) else float("nan"), h / (len(e) + h))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "config/sim.yaml"))
    ap.add_argument("--pokes", type=int, default=30, help="poke cycles per image size")
    ap.add_argument("--resets", type=int, default=8)
    ap.add_argument("--rmse", action="store_true", help="report the sensor's depth error instead")
    ap.add_argument("--scenes", type=int, default=20, help="--rmse: piles per item set")
    ap.add_argument("--points", type=int, default=50, help="--rmse: grasp points per pile")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.rmse:
        print(f"raw sensor depth error at grasp points ({args.scenes} piles x {args.points} points per set)")
        print(f"{'set':12s} {'class':12s} {'points':>7s} {'RMSE mm':>9s} {'median |e| mm':>14s} {'holes':>7s}")
        for name in SETS:
            for c, (n, rmse, med, hole) in sensor_rmse(args.config, name, args.scenes, args.points).items():
                print(f"{name:12s} {c:12s} {n:7d} {1e3 * rmse:9.1f} {1e3 * med:14.2f} {100 * hole:6.1f}%")
        return
    for size in (128, 512):
        r = bench_pokes(args.config, size, args.pokes if size == 128 else max(10, args.pokes // 2))
        print(f"poke cycle {size}x{size}: median {1e3 * r['cycle']:7.1f} ms  (capture {1e3 * r['capture']:.1f}, "
              f"contact {1e3 * r['contact']:.1f}, pick physics {1e3 * r['pick']:.1f} ms)")
    print(f"scene reset: median {1e3 * bench_reset(args.config, args.resets):.1f} ms")


if __name__ == "__main__":
    main()
