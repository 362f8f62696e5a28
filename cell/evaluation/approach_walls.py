"""Issue 26's walls: how many pokes the depth-guided approach leaves to the slow descent for a bin wall, and that
no guided poke touched a wall or met a surface above its stand-off.

    python bench/approach_walls.py [--pokes 300] [--seed 7] [--items consumer] [--out DIR] [--oracle-sigma 0.002]

The closed-loop bench's simulated cell (config/sim.yaml at config/ur5e_realsense.yaml's speeds, the random policy)
guided by the sensor's depth (descent.approach.sensor_guided: no model to train; --oracle-sigma: by the sim's true
depth as the promoted model), its empty-bin check by the sensor. It prints, as JSON: the pokes, the guided share,
the fallbacks by reason, the overshoots (the loop's count, the labels' and the sim's truth), the wall touches by the
sim's truth (the rim's first contact on a bin part above the floor), and the least gap between a guided cup's rim
and a wall's inner face (the bins of the config).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cell.evaluation import ROOT
from cell.evaluation.bench_collect import item_file
from cell.evaluation.closed_loop_bench import GroundTruthOracle, Mode, run_sim_loop, sim_loop_config, summarise

WALL_TOUCH_M = 0.005  # the rim's first contact on the bin (no item) this far over its floor: a wall, not the floor
MODE = Mode("walls", camera_px=128, n_items=(6, 10))


def wall_stats(cfg, data_dir: Path) -> dict:
    """From the store: wall touches by the sim's truth (all pokes, and guided ones) and the least rim-to-wall gap (m)
    of the guided pokes, where they went down (poke.extra["approach"]["xy"])."""
    from cell.safety import SafetyLimits
    from store import Store
    bins, r = SafetyLimits(cfg).bins, cfg.gripper.cup_diameter / 2
    touches, guided_touches, gaps = 0, 0, []
    with Store.open(data_dir, cell_id=cfg.cell.id) as store:
        for rec in store.records():
            p = rec.poke()
            e, b = p.extra, bins[p.bin]
            a = e.get("approach") or {}
            touched = bool(e.get("item_index") == -1 and e.get("contact_z") is not None and e["contact_z"] > b.lo[2] + WALL_TOUCH_M)
            touches += touched
            if a.get("guided"):
                guided_touches += touched
                gaps.append(float(np.min(b.half_xy - np.abs(b.local_xy(np.asarray(a["xy"], float))[0]))) - r)
    return {"wall_touches": touches, "wall_touches_guided": guided_touches,
            "min_rim_gap_guided_mm": round(min(gaps) * 1000, 1) if gaps else None,
            "guided_within_33mm_of_a_wall": int(sum(g < 0.033 for g in gaps))}  # the old rule's band (5 cm less the radius)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pokes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--items", default="consumer")
    ap.add_argument("--out", type=Path, default=ROOT / "data" / "approach_walls")
    ap.add_argument("--oracle-sigma", type=float, default=None,
                    help="guide by the sim's true depth with this sigma (m) as the promoted model, not by the sensor")
    args = ap.parse_args(argv)
    oracle = None if args.oracle_sigma is None else GroundTruthOracle(sigma=args.oracle_sigma)
    data = args.out / (f"{args.items}-{args.seed}" + ("" if oracle is None else f"-oracle{args.oracle_sigma:g}"))
    cfg = sim_loop_config(MODE, item_file(args.items), data, args.seed, guided=True,
                          overrides={"descent.approach.sensor_guided": True, "empty_bin.source": "sensor"})
    run = run_sim_loop(cfg, data, args.pokes, oracle, None if oracle is None else "oracle",
                       lambda msg: print(msg, file=sys.stderr, flush=True), "walls")
    s = summarise(run)
    keep = ("n", "guided", "guided_share", "fallbacks", "loop_overshoots", "overshoots", "overshoots_by_label",
            "overshoots_by_truth", "median_s", "median_s_guided_only", "errors")
    print(json.dumps({**{k: s[k] for k in keep}, **wall_stats(cfg, data)}, indent=1))
    return 0
