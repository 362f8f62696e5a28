"""Benchmark: bench/closed_loop.py's timing runs again, with the models a run of it trained, on a sim seed it
never used (after a change to the approach, or to read the figures on data they were not chosen on).

    python bench/closed_loop_recheck.py --models data/closed_loop/models --out DIR [--sim-seed 5011] [--mode full]

Per item set: the slow descent (`slow_pokes`) and the guided approach (until `guided_pokes` are guided, or
`max_guided_run` pokes), at config/ur5e_realsense.yaml's speeds; one line each, then OUT/results.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# One thread for torch: the loop predicts per frame, and more threads than cores beside a trainer slow it 6-fold.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from cell.evaluation.bench_collect import bench_out, fresh_dir, item_file
from cell.evaluation.closed_loop_bench import MODES, SETS, guided_count, run_sim_loop, sim_loop_config, summarise


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, required=True, help="a closed-loop run's models/ (one <set>/model.pt each)")
    ap.add_argument("--out", type=Path, required=True, help="where the runs' stores and results.json go")
    ap.add_argument("--sim-seed", type=int, default=5011)
    ap.add_argument("--mode", choices=sorted(MODES), default="full")
    args = ap.parse_args(argv)
    from model.inference import Predictor
    try:
        bench_out(args.out)
    except FileExistsError as exc:
        print(f"closed_loop_recheck: {exc}", file=sys.stderr)
        return 2
    m, res = MODES[args.mode], {"sim_seed": args.sim_seed, "mode": args.mode, "models": str(args.models)}

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)
    for name in SETS:
        path = args.models / name / "model.pt"
        if not path.is_file():
            say(f"no model for {name}: {path} is missing (run bench/closed_loop.py first)")
            return 2
        pred, res[name] = Predictor.load(path, device="cpu"), {}
        for way in ("slow", "guided"):
            data = fresh_dir(args.out / f"{name}_{way}")
            cfg = sim_loop_config(m, item_file(name), data, args.sim_seed, guided=way == "guided",
                                  overrides={"policy.empty_source": "sensor"})
            want = m.slow_pokes if way == "slow" else m.max_guided_run
            stop = None if way == "slow" else (lambda pokes: guided_count(pokes) >= m.guided_pokes)
            t0 = time.monotonic()
            s = res[name][way] = summarise(run_sim_loop(cfg, data, want, pred, f"{name}-model", say, f"[{name} {way}]", stop))
            print(f"{name} {way}: n={s['n']} median {s['median_s']:.2f} s of cell time, guided {s['guided']}, "
                  f"overshoots {s['overshoots']} (by label {s['overshoots_by_label']}, by sim truth {s['overshoots_by_truth']}; "
                  f"force faults in guided pokes {s['early_retracts_guided']}), guided-only median "
                  f"{s['median_s_guided_only']}, descent / the rest {s['median_descent_s']:.2f} / {s['median_rest_s']:.2f} s, "
                  f"fallbacks { {k: v['n'] for k, v in s['fallbacks'].items()} }, errors {len(s['errors'])} "
                  f"({time.monotonic() - t0:.0f} s)", flush=True)
        res[name]["speedup"] = res[name]["slow"]["median_s"] / res[name]["guided"]["median_s"]
        print(f"{name} speed-up {res[name]['speedup']:.2f}x", flush=True)
    from cell.evaluation.closed_loop_figures import standoff_audit_figure
    res["standoff_audit"] = standoff_audit_figure({n: args.out / f"{n}_guided" for n in SETS},
                                                  args.out / "standoff_audit.png", f"guided pokes, sim seed {args.sim_seed}")
    (args.out / "results.json").write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
