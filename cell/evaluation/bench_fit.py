"""`cell benchmark`'s trainings: the DbP models and the autoencoder, run as jobs side by side.

A job trains one network into its own folder and returns what the evaluation needs (the model file, the
run's validation metrics, its seconds); the evaluation loads the model file and predicts the test set
itself. A job whose folder holds a `job.json` for the same settings and the same store contents is not
run again, so an interrupted benchmark resumes where it stopped.

On a CPU the small models use cores poorly one at a time, so `workers` of them train side by side in
spawned processes, one thread each; on a GPU (or with one worker) they run here in turn. Each run is
seeded; the thread count changes only float rounding.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

JOB_FILE = "job.json"


@dataclass(frozen=True)
class Job:
    key: tuple  # (item set, method, seed index) or (item set, "curve", pokes), ...
    kind: str  # "dbp" | "autoencoder"
    roots: tuple[str, ...]  # the training stores
    cfg: dict = field(hash=False)  # TrainConfig fields
    out: Path = Path()
    cost: float = 1.0  # for scheduling: the largest first


def _identity(job_kind: str, roots, cfg: dict) -> dict:
    from model.data import store_max_id
    return {"kind": job_kind, "cfg": cfg, "roots": list(roots), "max_ids": [store_max_id(r) for r in roots]}


def _reuse(out: Path, identity: dict) -> dict | None:
    try:
        saved = json.loads((out / JOB_FILE).read_text())
    except (OSError, ValueError):
        return None
    if saved.get("identity") == identity and Path(saved.get("result", {}).get("model", "")).is_file():
        return saved["result"]
    return None


def run_job(kind: str, roots: tuple[str, ...], cfg: dict, out: Path, threads: int | None) -> dict:
    """Train one job (top-level, so that a worker process can run it); returns its result dict."""
    import torch
    if threads:
        torch.set_num_threads(threads)
    identity = _identity(kind, roots, cfg)
    done = _reuse(out, identity)
    if done is not None:
        return {**done, "reused": True}
    t0 = time.monotonic()
    result = _train_dbp(roots, cfg, out) if kind == "dbp" else _train_autoencoder(roots, cfg, out)
    result["seconds"] = time.monotonic() - t0
    out.mkdir(parents=True, exist_ok=True)
    (out / JOB_FILE).write_text(json.dumps({"identity": identity, "result": result}, indent=1, default=str))
    return result


def _train_dbp(roots, cfg: dict, out: Path) -> dict:
    from model.config import TrainConfig
    from model.train import train
    res = train(list(roots), TrainConfig.from_dict(cfg), out=out, registry=None, progress=False, log=lambda m: None,
                resume=True)
    m = res.get("metrics", {})
    keep = ("val_rmse_mm", "val_mae_mm", "val_n", "val_by", "train_n", "best_epoch", "best_val_rmse_mm", "train_loss")
    return {"model": res["model"], "metrics": {k: m.get(k) for k in keep}}


def _train_autoencoder(roots, cfg: dict, out: Path) -> dict:
    """The paper's autoencoder baseline (no pokes), and its bias correction fitted on the train split."""
    import torch

    from cell.evaluation.autoencoder import train_autoencoder
    from model.baselines import fit_bias
    from model.config import TrainConfig
    from model.data import PokeDataset, TensorSet
    from model.io import save_model
    from model.metrics import predict_points

    tc = TrainConfig.from_dict(cfg)
    ds = PokeDataset(list(roots), "train", tc.image_size, exclude_reasons=tc.exclude_reasons)
    tset = TensorSet.from_dataset(ds, tc.num_workers)
    net = train_autoencoder(tset, float(tset.t["z"].mean()), tc, log=lambda m: None)
    p = predict_points(net, tset.batches(torch.arange(len(tset)), 64), torch.device("cpu"))
    out.mkdir(parents=True, exist_ok=True)
    save_model(out / "model.pt", net, ds.size, {"config": cfg, "kind": "autoencoder"})
    return {"model": str(out / "model.pt"), "bias_m": fit_bias(p["z_hat"], p["z"]), "metrics": {"train_n": len(ds)}}


def run_jobs(jobs: list[Job], workers: int, on_done: Callable[[Job, dict], None], say) -> None:
    """Run `jobs` (`workers` side by side on a CPU), calling `on_done(job, result)` in this process as each ends."""
    import torch
    gpu = torch.cuda.is_available()
    workers = 1 if gpu else min(workers, os.cpu_count() or 1, len(jobs))
    order = sorted(jobs, key=lambda j: -j.cost)
    if workers <= 1:
        for j in order:
            on_done(j, run_job(j.kind, j.roots, j.cfg, j.out, None))
        return
    from concurrent.futures import as_completed

    from cell.evaluation.worker_pool import worker_pool
    threads = max(1, (os.cpu_count() or 1) // workers)
    say(f"training {len(jobs)} models, {workers} at a time")
    with worker_pool(workers) as pool:
        pending = {pool.submit(run_job, j.kind, j.roots, j.cfg, j.out, threads): j for j in order}
        for f in as_completed(pending):
            on_done(pending[f], f.result())
