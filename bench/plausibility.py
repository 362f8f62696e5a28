"""The plausibility mask on the sensor baselines, on VALIDATION pokes (issue 24): every baseline fitted on the
training stores' train split (validation carved out as training carves it), judged on their validation split,
plain and masked, with a 95 % two-stage cluster bootstrap interval over validation episodes and the paired ratio
masked / plain. The test split is never read.

    python bench/plausibility.py --set consumer DIR [DIR ...] --set adversarial DIR [DIR ...] [--out FILE.json]

Each store needs `cell_geometry` in its meta (`cell data geometry DIR --config FILE` on a copy).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROWS = ("sls_raw", "sls_bc", "sls_gf_bc", "sls_cup_min", "sls_cup_min_bc", "sls_image_median_bc")


def measure(name: str, roots: list[str], n_boot: int, seed: int) -> dict:
    from cell.bench_eval import best_baseline
    from model.baselines import sensor_baselines, split_from_records
    from model.data import DEFAULT_EXCLUDE, read_records
    from model.geometry import stores_geometry
    from model.stats import bootstrap_rmse, paired_ratio

    geom, why = stores_geometry(roots)
    if geom is None:
        raise SystemExit(f"{name}: {why}")
    train = [r for root in roots for r in read_records(root, "train", exclude_reasons=DEFAULT_EXCLUDE)]
    val = [r for root in roots for r in read_records(root, "val", exclude_reasons=DEFAULT_EXCLUDE)]
    t0 = time.monotonic()
    tr, va = split_from_records(train, geom), split_from_records(val, geom)
    rows = sensor_baselines(tr, va, with_pred=True)
    out = {"set": name, "stores": roots, "train_n": len(tr.z), "val_n": len(va.z),
           "val_episodes": int(len(np.unique(va.episodes))), "seconds": round(time.monotonic() - t0, 1), "rows": {}}

    def err(key: str) -> np.ndarray:
        return (rows[key]["pred"] - va.z) * 1000.0

    for key in (*ROWS, *(f"{k}_masked" for k in ROWS), "prior_cup_min", "prior_cup_min_bc", "const_mean"):
        ci = bootstrap_rmse(err(key), va.episodes, n=n_boot, seed=seed)
        out["rows"][key] = {"rmse_mm": rows[key]["rmse_mm"], "ci_mm": [ci.lo, ci.hi], "n": rows[key]["n"]}
    for k in ROWS:
        r = paired_ratio(err(f"{k}_masked"), err(k), va.episodes, n=n_boot, seed=seed)
        out["rows"][f"{k}_masked"]["ratio_to_plain"] = [r.value, r.lo, r.hi]
    # the best of all rows, chosen on the train split alone here (validation is what this reports)
    best, _ = best_baseline({k: {"train_rmse_mm": v["train_rmse_mm"]} for k, v in rows.items()}, len(tr.z), 0)
    plain_best, _ = best_baseline({k: {"train_rmse_mm": v["train_rmse_mm"]} for k, v in rows.items()
                                   if not k.endswith("_masked") and not k.startswith("prior_")}, len(tr.z), 0)
    for tag, key in (("best", best), ("best_unmasked", plain_best)):
        ci = bootstrap_rmse(err(key), va.episodes, n=n_boot, seed=seed)
        out[tag] = {"row": key, "rmse_mm": rows[key]["rmse_mm"], "ci_mm": [ci.lo, ci.hi]}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--set", nargs="+", action="append", required=True, metavar=("NAME", "DIR"))
    p.add_argument("--boot", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    results = [measure(s[0], s[1:], a.boot, a.seed) for s in a.set]
    for r in results:
        print(f"[{r['set']}] validation n={r['val_n']} pokes in {r['val_episodes']} episodes (train {r['train_n']}), {r['seconds']} s")
        for k, v in r["rows"].items():
            ratio = v.get("ratio_to_plain")
            extra = f"  masked/plain {ratio[0]:.3f} [{ratio[1]:.3f}, {ratio[2]:.3f}]" if ratio else ""
            print(f"  {k:28s} {v['rmse_mm']:8.1f} mm [{v['ci_mm'][0]:.1f}, {v['ci_mm'][1]:.1f}] n={v['n']}{extra}")
        for tag in ("best", "best_unmasked"):
            b = r[tag]
            print(f"  {tag} (on train): {b['row']} {b['rmse_mm']:.1f} mm [{b['ci_mm'][0]:.1f}, {b['ci_mm'][1]:.1f}]")
    if a.out:
        a.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
