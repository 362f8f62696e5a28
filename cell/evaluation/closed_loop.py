"""Benchmark: the promoted model closing the loop (issue 15's "Measure"), one table, ratios from one run.

    python bench/closed_loop.py [--quick | --mode full|medium|quick] [--out DIR] [--seed 0] [--no-emulator]

1. Cell time per poke on the simulated cell (its simulated clock) at config/ur5e_realsense.yaml's speeds and
   accelerations: the slow descent against the depth-guided approach, on consumer and adversarial items, with a
   model trained on 2,000 random pokes of each set; over the guided pokes (1,000 per set) the overshoots (loop's
   count and the labels' own evidence), the fallbacks by reason, and the labels' RMSE against the sim's truth;
   beside this end-to-end ratio, the approach's alone: the slow run's points replayed with the guided approach.
2. The same through the real UR driver (ur_rtde) against the UR emulator (config/sim_ur.yaml), 50 pokes each way
   alternating in blocks, in wall-clock seconds (the emulator runs in real time). Only one emulator may run on a machine.
3. Learning curves on adversarial items, random against uncertainty-led poking from the same seed (stages of
   125, 250, 500 and 1,000 pokes; small networks at 32 px): the pokes at which DbP RGB-D falls below the best
   sensor baseline, on one common, separately seeded test collection.
4. The false-"empty" rate of the empty-bin check, the sensor's depth against the model's, on adversarial bins.

Everything it makes lives under --out (default data/closed_loop[_quick]): a rerun reuses finished stages.
Progress goes to stderr, the table to stdout, everything to OUT/results.json. --quick: a few dozen pokes, short
training, 10 guided pokes, 5 emulator pokes each way, stages 40/80 (a check that it all runs, not a measurement).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cell.evaluation import ROOT
from cell.evaluation.closed_loop_bench import MODES, ClosedLoopBench, table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes: checks that every stage runs (~5 min on 2 cores)")
    ap.add_argument("--mode", choices=sorted(MODES), default=None,
                    help="full (the issue's sizes, 1-1.5 h), medium (indicative, ~40 min) or quick (= --quick)")
    ap.add_argument("--out", type=Path, default=None, help="where stores, models and results go (reused by a rerun)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-emulator", action="store_true", help="skip the UR emulator (another one runs on this machine)")
    args = ap.parse_args(argv)
    mode = MODES[args.mode or ("quick" if args.quick else "full")]
    out = args.out or ROOT / "data" / ("closed_loop" if mode.name == "full" else f"closed_loop_{mode.name}")

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)
    try:
        bench = ClosedLoopBench(mode, out, args.seed, say, emulator=not args.no_emulator)
    except FileExistsError as exc:
        say(f"closed_loop: {exc}")
        return 2
    results = bench.run()
    print(table(results))
    say(f"results: {out / 'results.json'} ({results['seconds'] / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
