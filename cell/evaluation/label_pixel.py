"""Where the labels' tails come from (issue 24): the cup's physics read at the label's pixel g, at the pixel the
policy commanded, and on the sim's true depth, on the TRAIN and VALIDATION splits of the training stores (the test
split is never read).

The label's pixel g is the tooltip's stop projected into the image. Where the rim caught a taller neighbour the cup
stopped above a lower surface, so g is not the pixel the policy aimed at and g's own visible point is not where the
cup was: from g alone the stop is ambiguous, on the true depth too. Each reading here has a mean bias fitted on the
split it is read on (the cup's compression), so the rows compare shapes, not offsets:

- `visible@g`: the base-frame footprint over g's visible point (model/prior.py `world_footprint`: `cup_world_residual`'s base);
- `crossings@g`: the mean of the stops consistent with a contact seen at g (`world_crossings`: `cup_cross_residual`'s base);
- `visible@cmd`: the base-frame footprint over the commanded pixel's visible point: the question the cell asks the
  model before a poke (where will the cup stop if I aim here?), which g's label answers only where the two agree.

    python bench/label_pixel.py DIR [DIR ...] [--split train|val] [--out FILE.json]

Each store needs `cell_geometry` in its meta, and the true depth (`gt_depth`, sim stores) for the true-depth rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

READINGS = ("visible@g", "crossings@g", "visible@cmd")
REFERENCE = ("crossings@g", "masked sensor")  # the best reading of the sensor at g: what each row is paired against


def _commanded(roots: list[str]) -> dict[tuple[str, int], tuple[float, float]]:
    from model.data import open_store

    out = {}
    for root in roots:
        with open_store(root) as s:
            out.update({(str(root), int(r["id"])): (float(r["cmd_u"]), float(r["cmd_v"]))
                        for r in s.rows(("id", "cmd_u", "cmd_v"))})
    return out


def readings(geom, records: list[dict], depths: list[np.ndarray]) -> dict[str, np.ndarray]:
    from model.baselines import world_prior_at_points

    vis, cross = world_prior_at_points(geom, records, depths, readings=("visible", "cross"))
    cmd = _commanded(sorted({r["root"] for r in records}))
    at_cmd = [{**r, "g_u": cmd[(str(r["root"]), int(r["id"]))][0], "g_v": cmd[(str(r["root"]), int(r["id"]))][1]}
              for r in records]
    return {"visible@g": vis, "crossings@g": cross, "visible@cmd": world_prior_at_points(geom, at_cmd, depths)}


def measure(roots: list[str], split: str, n_boot: int = 2000, seed: int = 0) -> dict:
    from model.baselines import split_from_records
    from model.data import DEFAULT_EXCLUDE, read_records
    from model.geometry import stores_geometry
    from model.stats import bootstrap_rmse, paired_ratio
    from store import read_frame

    geom, why = stores_geometry(roots)
    if geom is None:
        raise SystemExit(f"{', '.join(roots)}: {why}")
    recs = [r for root in roots for r in read_records(root, split, exclude_reasons=DEFAULT_EXCLUDE)]
    if not recs:
        raise SystemExit(f"{', '.join(roots)}: no usable {split} pokes")
    t0 = time.monotonic()
    sp = split_from_records(recs, geom)
    sources = {"masked sensor": sp.masked}
    out = {"stores": roots, "split": split, "n": len(recs), "episodes": int(len(np.unique(sp.episodes))), "rows": [],
           "reference": f"{REFERENCE[0]} on the {REFERENCE[1]}"}
    try:
        sources["true depth"] = [read_frame(r["root"], r["frame_file"], keys=("gt_depth",))["gt_depth"] for r in recs]
    except (KeyError, OSError) as exc:  # a real cell's store holds no truth
        out["note"] = f"no true depth in these stores ({exc}): its rows are left out"
    errs = {}
    for source, depths in sources.items():
        for name, pred in readings(geom, recs, depths).items():
            err = (pred - sp.z) * 1000.0
            errs[(name, source)] = err - np.nanmean(err)  # the split's own mean bias
    for (name, source), err in errs.items():
        ci = bootstrap_rmse(err, sp.episodes, n=n_boot, seed=seed)
        r = paired_ratio(err, errs[REFERENCE], sp.episodes, n=n_boot, seed=seed)
        e2 = np.sort(err[np.isfinite(err)] ** 2)[::-1]
        out["rows"].append({"reading": name, "depth": source, "rmse_mm": ci.value, "ci_mm": [ci.lo, ci.hi],
                            "mae_mm": float(np.nanmean(np.abs(err))), "ratio": [r.value, r.lo, r.hi],
                            "worst_1pct_share": float(e2[:max(1, len(e2) // 100)].sum() / e2.sum())})
    out["seconds"] = round(time.monotonic() - t0, 1)
    return out


def table(res: dict) -> str:
    lines = [f"{', '.join(res['stores'])}: {res['split']} split, {res['n']} pokes in {res['episodes']} episodes "
             "(each reading's mean bias fitted on these pokes)",
             f"| reading | depth | RMSE mm [95 %] | ratio to {res['reference']} [95 %] | MAE mm | worst 1 % of pokes' share of the squared error |",
             "|---|---|---|---|---|---|"]
    if res.get("note"):
        lines.insert(1, res["note"])
    for r in res["rows"]:
        lines.append(f"| {r['reading']} | {r['depth']} | {r['rmse_mm']:.2f} [{r['ci_mm'][0]:.2f}, {r['ci_mm'][1]:.2f}] | "
                     f"{r['ratio'][0]:.3f} [{r['ratio'][1]:.3f}, {r['ratio'][2]:.3f}] | "
                     f"{r['mae_mm']:.2f} | {100 * r['worst_1pct_share']:.0f} % |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stores", nargs="+", help="training stores of one item set (with cell_geometry)")
    ap.add_argument("--split", choices=("train", "val"), default="train", help="never test")
    ap.add_argument("--bootstrap", type=int, default=2000)
    ap.add_argument("--out", help="also write the figures as JSON here")
    args = ap.parse_args(argv)
    res = measure(args.stores, args.split, args.bootstrap)
    print(table(res))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
