"""Training recipes with and without what calibration knows, on VALIDATION pokes (issue 24).

Trains each recipe (model.train, same budget and seed) on an item set's training stores, then scores every model
on the same validation pokes: RMSE with a 95 % two-stage cluster bootstrap interval over validation episodes, the
paired ratio to the first recipe, and the raw sensor's (plain and plausibility-masked) on those pokes. The stores'
test split is evaluated by model.train at its end as always; this script does not read it.

    python bench/geometry_ab.py --out DIR --name consumer DIR [DIR ...] [--epochs 6] [--recipes a,b,...]

The stores need `cell_geometry` in their meta (`cell data geometry DIR --config FILE` on a copy).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

BASE = dict(backbone="small", image_size=64, batch_size=32, lr=3e-3, num_workers=0, cache="always", warmup_epochs=1,
            eval_every=1, loss="mdbp", use_depth=True)
RECIPES = {  # name -> the settings over BASE
    "residual_plain": dict(prior="cup_min_residual", plausibility=False),  # today's best recipe
    "channel_masked_geom": dict(prior="cup_min_channel", plausibility=True, geometry_channels=True),
    "none_plain": dict(prior="none", plausibility=False),
    "residual_masked": dict(prior="cup_min_residual", plausibility=True),
    "residual_masked_geom": dict(prior="cup_min_residual", plausibility=True, geometry_channels=True),
}


def val_points(model_path: Path, roots: list[str], size) -> dict:
    from model.data import PokeDataset, loader
    from model.io import load_model
    from model.metrics import predict_points

    net, header = load_model(model_path)
    ds = PokeDataset(roots, "val", None, size=tuple(header["input_size"]))
    p = predict_points(net, loader(ds, 64), "cpu")
    p["uid"] = [ds.records[int(i)]["uid"] for i in p["index"]]
    p["episode"] = np.array([hash((ds.records[int(i)]["root"], ds.records[int(i)]["episode"])) % (2**31) for i in p["index"]])
    return p


def main(argv=None) -> int:
    a = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--name", nargs="+", required=True, metavar=("NAME", "DIR"))
    a.add_argument("--epochs", type=int, default=6)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--recipes", default="residual_plain,channel_masked_geom,none_plain,residual_masked")
    a.add_argument("--boot", type=int, default=2000)
    args = a.parse_args(argv)
    import torch

    from model.baselines import split_from_records
    from model.config import TrainConfig
    from model.data import read_records
    from model.geometry import stores_geometry
    from model.stats import bootstrap_rmse, paired_ratio
    from model.train import train

    name, roots = args.name[0], args.name[1:]
    out = args.out / name
    out.mkdir(parents=True, exist_ok=True)
    recipes = args.recipes.split(",")
    runs = {}
    for r in recipes:
        cfg = TrainConfig.from_dict({**BASE, **RECIPES[r], "epochs": args.epochs, "seed": args.seed})
        done = out / r / "run.json"
        if done.is_file() and json.loads(done.read_text())["config"] == cfg.to_dict():  # a rerun scores what is trained
            runs[r] = json.loads(done.read_text())["run"]
            continue
        t0 = time.monotonic()
        res = train(roots, cfg, out / r, registry=False, progress=False)
        runs[r] = {"seconds": round(time.monotonic() - t0, 1), "threads": torch.get_num_threads(),
                   "best_epoch": res["metrics"].get("best_epoch"), "val_rmse_mm_train": res["metrics"].get("val_rmse_mm")}
        done.write_text(json.dumps({"config": cfg.to_dict(), "run": runs[r]}))
        print(f"[{name}] {r}: trained in {runs[r]['seconds']} s, val {runs[r]['val_rmse_mm_train']:.2f} mm "
              f"(best epoch {runs[r]['best_epoch']})", flush=True)
    pts = {r: val_points(out / r / "model.pt", roots, None) for r in recipes}
    uids = pts[recipes[0]]["uid"]
    assert all(p["uid"] == uids for p in pts.values()), "the recipes' validation pokes differ"
    z, ep = pts[recipes[0]]["z"], pts[recipes[0]]["episode"]
    geom, _ = stores_geometry(roots)
    val = [r for root in roots for r in read_records(root, "val")]
    by_uid = {r["uid"]: i for i, r in enumerate(val)}
    from model.baselines import at_points

    sv = split_from_records([val[by_uid[u]] for u in uids], geom)
    sensors = {"sensor_raw": at_points(sv.depths, sv.g), "sensor_raw_masked": at_points(sv.masked, sv.g)}
    ref = (pts[recipes[0]]["z_hat"] - z) * 1000
    rows = {}
    for k, pred in [*((r, pts[r]["z_hat"]) for r in recipes), *sensors.items()]:
        e = (pred - z) * 1000
        ci = bootstrap_rmse(e, ep, n=args.boot, seed=0)
        ratio = paired_ratio(e, ref, ep, n=args.boot, seed=0)
        rows[k] = {"rmse_mm": ci.value, "ci_mm": [ci.lo, ci.hi], "ratio_to_first": list(ratio), **runs.get(k, {})}
        print(f"[{name}] {k:24s} {ci.value:7.2f} mm [{ci.lo:.2f}, {ci.hi:.2f}]  / {recipes[0]}: "
              f"{ratio.value:.3f} [{ratio.lo:.3f}, {ratio.hi:.3f}]", flush=True)
    (out / "results.json").write_text(json.dumps({"n": len(z), "episodes": int(len(np.unique(ep))), "rows": rows,
                                                  "base": BASE, "epochs": args.epochs, "recipes": {r: RECIPES[r] for r in recipes}}, indent=1))
    print(f"[{name}] n = {len(z)} validation pokes in {len(np.unique(ep))} episodes", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
