"""`cell benchmark`: the paper's Table I on the simulated cell, end to end, with intervals.

For each item set: collect training pokes (one or more collection seeds) and a separately seeded test
collection with the real collection daemon on the simulated cell (`cell.evaluation.bench_collect`); fit the sensor
baselines on the train split; train the autoencoder and the DbP variants from several seeds
(`cell.evaluation.bench_fit`); measure everything at the same test pokes with bootstrap intervals, the paired ratio
of DbP RGB-D to the best sensor baseline, discard curves with bands and a learning curve
(`cell.evaluation.bench_eval`); write `DIR/report.md`, `DIR/results.json` and figures (`cell.evaluation.report`). Every
stage reuses what a previous run of the same preset left in DIR, so an interrupted benchmark resumes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cell.evaluation.bench_collect import ROOT, bench_out, collect, item_file, sim_config  # noqa: F401 (the benchmark's public names)


@dataclass(frozen=True)
class Preset:
    picks: dict[str, int]  # training pokes collected per item set (over all its collection seeds)
    camera_px: int  # simulated sensor resolution (square)
    n_items: tuple[int, int]  # items per bin fill (one episode), training and test collections alike
    train: dict[str, Any]  # TrainConfig fields shared by every model
    test_picks: int = 400  # usable pokes of each item set's own test collection, at least
    test_episodes: int = 20  # episodes of the test collection, at least
    collections: int = 1  # training collections per item set, each of its own sim seed, pooled for training
    seeds: int = 3  # training seeds of the RGB-D rows
    rgb_seeds: int | None = None  # of the RGB rows (None: as `seeds`)
    beta_nll: float | None = None  # also a beta-NLL RGB-D row with this beta (its own row; LL-DbP is plain NLL)
    prior: str | None = None  # also an M-DbP RGB-D row with this physics prior (training.prior)
    prior_band: float = 0.0  # that row's training.prior_band (a world prior's +- band channels; m)
    extra_seeds: int = 1  # training seeds of those extra rows
    curve: tuple[int, ...] = ()  # learning-curve sizes (train + validation pokes), below the full stores
    curve_epoch_cap: float = 2.0  # a smaller set trains for up to this many times the epochs (towards equal steps)
    ae_epochs: int | None = None  # autoencoder epochs (default: the DbP models')
    ae_image_size: int | None = None  # autoencoder width (default: training.image_size)
    workers: int = 1  # collections and trainings run side by side on a CPU-only machine (one thread each)
    bootstrap: int = 2000  # bootstrap replicates per interval
    note: str = ""


PRESETS = {
    "smoke": Preset(
        picks={"consumer": 800, "adversarial": 800}, camera_px=128, n_items=(3, 5), test_picks=400, test_episodes=20,
        train=dict(backbone="small", image_size=32, epochs=8, batch_size=32, lr=3e-3, num_workers=0,
                   cache="always", warmup_epochs=2, eval_every=8), seeds=3, rgb_seeds=2, ae_epochs=6,
        curve=(150, 300), workers=2,
        note="2 CPU cores in <= 10 minutes: 800 training pokes and a 400-poke test collection per item set, "
             "a small network at 32 px, short training"),
    "standard": Preset(
        picks={"consumer": 2000, "adversarial": 2000}, camera_px=128, n_items=(6, 10), test_picks=1500,
        test_episodes=20, collections=2,
        # Whole frames at 64 px, not crops of the native 128 px: networks trained on 64 px crops did worse on
        # whole frames than whole-frame training (tests/model/test_model_crops.py; docs/measurements.md), and a 128 px
        # frame is only four stride-32 cells across. Crops pay at frames well above 128 px.
        # Converged training (docs/model-recipe.md): the cosine schedule decays over 10 epochs and the last epoch is
        # kept (the validation minima at the peak rate are noise, and the variance head is not yet trained there);
        # J_V on log r^2 (var_target) ranks errors where r^2 did not. The headline's prior is the cup's footprint in the
        # base frame with its +-6 mm band as inputs (on validation 0.88 of the image-disc prior's RMSE over two seeds,
        # discarding 20 % gaining 20-23 % against 8-19 %). Three seeds for the headline (the prior row),
        # one for the others; the learning curve at equal optimiser steps (curve_epoch_cap 8).
        train=dict(backbone="small", image_size=64, epochs=10, batch_size=32, lr=3e-3, num_workers=0, cache="always",
                   warmup_epochs=1, eval_every=2, restore_best=False, var_target="log_r2"),
        seeds=1, rgb_seeds=1, prior="cup_world_residual", prior_band=0.006, extra_seeds=3, ae_epochs=4, ae_image_size=64,
        curve=(250, 1000), curve_epoch_cap=8.0, workers=2,
        note="2 CPU cores in about 60 minutes (55 min end to end at load 4-9, 2026-12-24): 2,000 training pokes per item "
             "set from two collection seeds, a 1,500-poke test collection, a 128 px sensor trained on whole frames "
             "at 64 px to convergence (10 epochs, the last kept), 3 seeds for the headline (the prior row), the "
             "learning curve at equal optimiser steps; the headline's prior the cup's footprint in the base frame"),
    "paper-sim": Preset(
        picks={"consumer": 12000, "adversarial": 6000}, camera_px=512, n_items=(15, 25), test_picks=3000,
        test_episodes=40, collections=2,
        train=dict(backbone="resnet101", image_size=320, epochs=30, batch_size=16, lr=1e-3, num_workers=8,
                   warmup_epochs=3, eval_every=5),
        seeds=3, beta_nll=0.5, prior="cup_min_residual", extra_seeds=3, curve=(500, 1000, 2000, 4000),
        note="for a GPU: ResNet-101 FPN at 320 px on 12k / 6k training pokes, a fifth and two fifths of the "
             "paper's 58k / 15k; trained from scratch unless --set pretrained=PATH gives a backbone's weights"),
}


@dataclass(frozen=True)
class Method:
    loss: str  # mdbp | lldbp
    use_depth: bool
    beta: float = 0.0  # nll_beta: 0 is the paper's Gaussian NLL
    prior: str = "none"
    prior_band: float = 0.0

    def cfg(self) -> dict:
        return {"loss": self.loss, "use_depth": self.use_depth, "nll_beta": self.beta, "prior": self.prior,
                "prior_band": self.prior_band}


def dbp_methods(preset: Preset) -> dict[str, tuple[Method, int]]:
    """The DbP rows this preset trains, each with its number of training seeds."""
    rgb = preset.seeds if preset.rgb_seeds is None else preset.rgb_seeds
    m = {"mdbp_rgb": (Method("mdbp", False), rgb), "lldbp_rgb": (Method("lldbp", False), rgb),
         "mdbp_rgbd": (Method("mdbp", True), preset.seeds), "lldbp_rgbd": (Method("lldbp", True), preset.seeds)}
    if preset.beta_nll:
        m["lldbp_beta_rgbd"] = (Method("lldbp", True, beta=float(preset.beta_nll)), preset.extra_seeds)
    if preset.prior:
        m["mdbp_prior_rgbd"] = (Method("mdbp", True, prior=preset.prior, prior_band=preset.prior_band), preset.extra_seeds)
    return {k: v for k, v in m.items() if v[1] > 0}


def objective(method: Method, train: dict) -> str:
    """What a DbP row's network was trained to minimise, in words (report.md's objectives)."""
    if method.loss == "mdbp":
        jv = ("mean((stopgrad(log(r^2 + eps)) + 1.27 - log V_hat)^2), the log-chi-square bias corrected"
              if train.get("var_target") == "log_r2" else "mean((stopgrad(r^2) - V_hat)^2)")
        text = f"J_Z + lambda_V J_V (M-DbP, lambda_V = {train.get('lambda_v', 1.0):g}; J_V = {jv})"
    else:
        warm = int(train.get("warmup_epochs", 0))
        name = "the paper's Gaussian NLL (beta = 0)" if not method.beta else f"beta-NLL (Seitzer et al. 2022, beta = {method.beta:g})"
        text = name + (f", after {warm} epoch(s) of J_Z alone: a warm-up schedule, not another objective" if warm else "")
    band = f", the prior at the cup's radius +- {1000 * method.prior_band:g} mm as two more inputs" if method.prior_band else ""
    return text + (f"; Z_hat a residual over the sensor's cup-footprint minimum (training.prior = {method.prior})"
                   if method.prior == "cup_min_residual" else
                   f"; Z_hat a residual over the cup's footprint in the base frame: the highest sensed point within the "
                   f"cup's radius of the visible point (training.prior = {method.prior}{band})" if method.prior == "cup_world_residual" else
                   f"; Z_hat a residual over the mean of the stops consistent with a contact seen at g (the cup's footprint "
                   f"in the base frame rendered into the image), their nearest and the visible point's reading as two more "
                   f"inputs (training.prior = {method.prior}{band})" if method.prior == "cup_cross_residual" else
                   f"; the cup-footprint minimum as input channels (training.prior = {method.prior})" if method.prior != "none" else "")


# ------------------------------------------------------------------------------------------ run
@dataclass
class _SetRun:
    """One item set's state through the run."""

    data: Any  # cell.evaluation.bench_eval.SetData
    rows: dict = field(default_factory=dict)
    base_preds: dict = field(default_factory=dict)  # baseline -> test predictions (m)
    results: dict = field(default_factory=dict)  # (method, seed index) -> job result
    points: dict = field(default_factory=dict)  # (method, seed index) -> test predictions
    dbp: str = "mdbp_rgbd"  # the headline's DbP RGB-D variant (chosen on validation)
    best: str = "sls_raw"  # the best sensor baseline (chosen on train + validation)
    best_by: str = ""
    curve: list = field(default_factory=list)


def run_benchmark(preset_name: str | Preset, out: Path, seed: int = 0, items: Path | None = None,
                  say: Callable[[str], None] = print, training: dict | None = None) -> dict:
    """`preset_name`: a name from PRESETS, or a Preset of one's own (tests use tiny ones). `training`: fields
    that override the preset's training settings for every model (e.g. `pretrained`), checked here."""
    if isinstance(preset_name, Preset):
        preset, preset_name = preset_name, "custom"
    elif preset_name in PRESETS:
        preset = PRESETS[preset_name]
    else:
        raise ValueError(f"unknown preset {preset_name!r}: choose one of {', '.join(PRESETS)}")
    if training:
        from model.config import TrainConfig
        preset = replace(preset, train={**preset.train, **training})
        TrainConfig.from_dict(preset.train)  # a bad key or value: ConfigError (a ValueError) naming it
        if training.get("pretrained") and not Path(training["pretrained"]).is_file():
            raise FileNotFoundError(f"--set pretrained={training['pretrained']}: no such file")
    sets = {items.stem: items} if items else {n: item_file(n) for n in preset.picks}
    for path in sets.values():
        if not path.is_file():
            raise FileNotFoundError(f"item set {path} does not exist")
    return _Benchmark(preset, preset_name, Path(out), seed, sets, say).run()


class _Benchmark:
    """The stages of one run, in order: collect, baselines, train, choose, learning curve, report."""

    def __init__(self, preset: Preset, name: str, out: Path, seed: int, sets: dict[str, Path], say):
        import torch

        from model.config import TrainConfig
        self.preset, self.name, self.out, self.seed, self.sets, self.say = preset, name, bench_out(out), seed, sets, say
        self.base = TrainConfig.from_dict({**preset.train, "device": "auto", "seed": seed})
        self.methods = dbp_methods(preset)
        self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.cup = float(sim_config(preset, next(iter(sets.values())), out / "data", seed).gripper.cup_diameter)
        self.runs: dict[str, _SetRun] = {}
        self.t0 = time.monotonic()

    def run(self) -> dict:
        from cell.evaluation import bench_collect as bc
        plan = bc.plan(self.preset, self.sets, self.out, self.seed)
        bc.collect_all(self.preset, plan, self.say)
        self.collect_seconds = time.monotonic() - self.t0
        self.baselines()
        self.train()
        self.choose()
        self.learning_curve()
        return self.report()

    def job_cfg(self, method: Method, s: int) -> dict:
        return {**self.base.to_dict(), **method.cfg(), "seed": self.seed + s}

    def cost(self, epochs: int, pokes: int = 1) -> float:
        return (self.base.crop_px or self.base.image_size) ** 2 * epochs * pokes

    def baselines(self) -> None:
        from cell.evaluation import bench_collect as bc
        from cell.evaluation import bench_eval as be
        for name in self.sets:
            d = be.load_set(name, bc.training_dirs(self.out, name, self.preset.collections), bc.test_dir(self.out, name),
                            self.base.exclude_reasons)
            run = self.runs[name] = _SetRun(d)
            t0 = time.monotonic()
            run.rows, run.base_preds = be.baseline_rows(d, self.cup, self.preset.bootstrap, self.seed)
            run.best, run.best_by = be.best_baseline(run.rows, len(d.train.z), be.n_val(d))
            self.say(f"[{name}] {len(d.train.z)} train / {be.n_val(d)} validation pokes; test: {len(d.z)} pokes in "
                     f"{len(np.unique(d.episodes))} episodes. Sensor: raw {run.rows['sls_raw']['rmse_mm']:.1f} mm, best on "
                     f"train+validation {run.best} {run.rows[run.best]['rmse_mm']:.1f} mm ({time.monotonic() - t0:.0f} s)")

    def train(self) -> None:
        """The autoencoder and every DbP row of every item set, then their rows."""
        from cell.evaluation import bench_eval as be
        from cell.evaluation.bench_fit import Job, run_jobs
        jobs = []
        for name, run in self.runs.items():
            folder, roots = self.out / "models" / name, tuple(run.data.train_roots)
            ae = {**self.base.to_dict(), "crop_px": None, "prior": "none",
                  "image_size": self.preset.ae_image_size or self.base.image_size, "epochs": self.preset.ae_epochs or self.base.epochs}
            jobs.append(Job((name, "autoencoder", 0), "autoencoder", roots, ae, folder / "autoencoder", ae["image_size"] ** 2 * ae["epochs"]))
            for method, (m, n_seeds) in self.methods.items():
                jobs += [Job((name, method, s), "dbp", roots, self.job_cfg(m, s), folder / f"{method}_seed{self.seed + s}",
                             self.cost(self.base.epochs)) for s in range(n_seeds)]

        def fitted(job, result):
            name, method, s = job.key
            run = self.runs[name]
            run.results[method, s] = result
            if job.kind != "dbp":
                self.say(f"[{name}] autoencoder trained ({_took(result)})")
                return
            run.points[method, s] = p = be.predict_test(run.data, result["model"], self.device)
            rmse = math.sqrt(np.mean(((p["z_hat"] - run.data.z) * 1000) ** 2))
            self.say(f"[{name}] {method} seed {self.seed + s}: test {rmse:.1f} mm, validation "
                     f"{_mm(result['metrics'].get('val_rmse_mm'))} mm ({_took(result)})")
        run_jobs(jobs, self.preset.workers, fitted, self.say)
        n_boot = self.preset.bootstrap
        for run in self.runs.values():
            run.rows.update(be.autoencoder_rows(run.data, run.results["autoencoder", 0], self.device, n_boot, self.seed))
            for method, (m, n_seeds) in self.methods.items():
                run.rows[method] = be.dbp_row(run.data, [run.points[method, s] for s in range(n_seeds)],
                                              [run.results[method, s] for s in range(n_seeds)], n_boot, self.seed,
                                              objective(m, self.preset.train))

    def choose(self) -> None:
        """The headline's DbP RGB-D variant: the lowest validation RMSE (mean over its seeds)."""
        for run in self.runs.values():
            val = {k: run.rows[k]["val_rmse_mm"] for k in self.methods
                   if k.endswith("_rgbd") and run.rows[k].get("val_rmse_mm") is not None}
            run.dbp = min(val, key=val.get) if val else "mdbp_rgbd"

    def learning_curve(self) -> None:
        """The chosen variant (first seed) and the chosen baseline, refitted, on prefixes of the training stores;
        a smaller prefix trains for more epochs (up to `curve_epoch_cap` times), towards the same number of steps."""
        from cell.evaluation import bench_collect as bc
        from cell.evaluation import bench_eval as be
        from cell.evaluation.bench_fit import Job, run_jobs
        jobs = []
        for name, run in self.runs.items():
            full = len(run.data.train.z) + be.n_val(run.data)
            for pokes in sorted(p for p in self.preset.curve if p < full):
                roots = bc.prefix_stores([Path(r) for r in run.data.train_roots], pokes,
                                         self.out / "data" / "curve" / f"{name}_{pokes}", self.base.exclude_reasons)
                scale = max(1.0, min(self.preset.curve_epoch_cap, full / pokes))
                cfg = self.job_cfg(self.methods[run.dbp][0], 0)
                cfg.update(epochs=max(1, round(self.base.epochs * scale)), warmup_epochs=round(self.base.warmup_epochs * scale))
                cfg["eval_every"] = cfg["epochs"]
                jobs.append(Job((name, "curve", pokes), "dbp", tuple(str(r) for r in roots), cfg,
                                self.out / "models" / name / f"curve_{run.dbp}_{pokes}", self.cost(cfg["epochs"], pokes)))

        def fitted(job, result):
            name, _, pokes = job.key
            run = self.runs[name]
            p = be.predict_test(run.data, result["model"], self.device)
            row, pred = be.refit_baseline(run.data, [Path(r) for r in job.roots], run.best, self.cup)
            point = be.curve_point(run.data, pokes, result, p, row, pred, self.preset.bootstrap, self.seed)
            run.curve.append({**point, "epochs": job.cfg["epochs"]})
            self.say(f"[{name}] learning curve at {pokes} pokes: {run.dbp} {point['dbp'][0]:.1f} mm, "
                     f"{run.best} {point['baseline'][0]:.1f} mm")
        if jobs:
            run_jobs(jobs, self.preset.workers, fitted, self.say)

    def report(self) -> dict:
        from cell.evaluation import bench_collect as bc
        from cell.evaluation import bench_eval as be
        from cell.evaluation.report import label, write_report
        from model.stats import learning_curve_crossing
        n_boot, seed = self.preset.bootstrap, self.seed
        results: dict[str, Any] = {"datasets": {}, "paired": {}, "discard": {}, "learning_curve": {}, "data": {}}
        figs, notes = {}, []
        for name, run in self.runs.items():
            d, dbp, best = run.data, run.dbp, run.best
            seeds = range(self.methods[dbp][1])
            results["paired"][name] = be.paired(d, dbp, [(run.points[dbp, s]["z_hat"] - d.z) * 1000 for s in seeds], best,
                                                run.base_preds[best], n_boot, seed,
                                                {"dbp_chosen_by": "validation RMSE (mean over seeds)", "baseline_chosen_by": run.best_by})
            results["discard"][name] = {k: be.discard_bands(d, [run.points[k, s] for s in range(n)], n_boot, seed)
                                        for k, (_, n) in self.methods.items()}
            full = {"pokes": len(d.train.z) + be.n_val(d), "train_n": run.rows[dbp]["train_n"], "epochs": self.base.epochs,
                    "dbp": list(_interval((run.points[dbp, 0]["z_hat"] - d.z) * 1000, d.episodes, n_boot, seed)),
                    "baseline": [run.rows[best]["rmse_mm"], *run.rows[best]["rmse_ci_mm"]],
                    "seconds": run.rows[dbp]["train_seconds"][0]}
            pts = sorted(run.curve, key=lambda p: p["pokes"]) + [full]
            results["learning_curve"][name] = {
                "dbp": dbp, "baseline": best, "seed": seed, "points": pts,
                "crossing_train_n": learning_curve_crossing({p["train_n"]: p["dbp"] for p in pts},
                                                            {p["train_n"]: p["baseline"] for p in pts})}
            results["data"][name] = {
                "train_stores": d.train_roots, "test_store": d.test_root, "train_n": len(d.train.z), "val_n": be.n_val(d),
                "test_n": len(d.z), "test_episodes": int(len(np.unique(d.episodes))),
                "train_seeds": [seed + k * bc.COLLECTION_SEED_STRIDE for k in range(self.preset.collections)],
                "test_seed": seed + bc.TEST_SEED_OFFSET}
            results["datasets"][name] = run.rows
            rgbd = [k for k in self.methods if k.endswith("_rgbd")]
            errors = {"sensor raw": (run.base_preds["sls_raw"] - d.z) * 1000,
                      f"{label(best)} (best sensor)": (run.base_preds[best] - d.z) * 1000,
                      **{label(k): (run.points[k, 0]["z_hat"] - d.z) * 1000 for k in rgbd}}
            stud = {label(k): (run.points[k, 0]["z_hat"] - d.z) / np.sqrt(run.points[k, 0]["v_hat"]) for k in rgbd}
            bands = {label(k): results["discard"][name][k] for k in rgbd}
            panel = run.results.get(("mdbp_rgbd", 0), {}).get("model")
            figs[name] = be.figures(d, self.out, errors, stud, bands, results["learning_curve"][name], panel, (label(dbp), label(best)))
            notes += [f"{name}: {k} chose sigma {r['sigma_px']:.3g} px at the edge of its grid {r['sigma_grid_px']}"
                      for k, r in run.rows.items() if r.get("at_grid_edge")]
        took = time.monotonic() - self.t0
        p = self.preset
        results["objectives"] = {"rows": {k: objective(m, p.train) for k, (m, _) in self.methods.items()}, **be.objective_reach()}
        results["meta"] = {"preset": self.name, "seed": seed, "seeds_per_model": {k: n for k, (_, n) in self.methods.items()},
                           "camera_px": p.camera_px, "n_items": list(p.n_items), "train": p.train, "collections": p.collections,
                           "bootstrap": n_boot, "cup_diameter_m": self.cup, "seconds": round(took),
                           "collect_seconds": round(self.collect_seconds), "note": p.note}
        results = be.clean(results)
        path = write_report(self.out, results, figs, notes)
        self.say(f"benchmark done in {took / 60:.1f} min: {path}")
        return results


def _interval(err_mm, episodes, n_boot, seed):
    from model.stats import bootstrap_rmse
    return bootstrap_rmse(err_mm, episodes, n=n_boot, seed=seed)


def _mm(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def _took(result: dict) -> str:
    return "reused" if result.get("reused") else f"{result['seconds']:.0f} s"


# ------------------------------------------------------------------------------------- a real store
def evaluate_store(data_dir: Path, out: Path, say: Callable[[str], None] = print) -> dict:
    """`cell eval`: the sensor baselines and every model in the store's registry, at its test grasp points
    (the store's test split: read for this report only). Baselines are fitted on the train split; intervals
    resample the test episodes. Models are measured at their own input size; the sensor at full resolution."""
    from cell.evaluation import bench_eval as be
    from cell.evaluation.report import discard_band_figure, qq_figure, signed_error_histograms, write_report
    from model.baselines import at_points, split_from_records
    from model.data import DEFAULT_EXCLUDE, read_records
    from model.metrics import point_metrics
    from model.registry import Registry

    data_dir, out = Path(data_dir), Path(out)
    name = data_dir.name
    test_recs, train_recs = read_records(data_dir, "test"), read_records(data_dir, "train")
    if len(test_recs) < 5:
        raise ValueError(f"{data_dir}: only {len(test_recs)} test-split pokes (every 10th episode is test)")
    d = be.SetData(name, [str(data_dir)], str(data_dir), DEFAULT_EXCLUDE, test_recs, split_from_records(test_recs),
                   split_from_records(train_recs), None, test_split="test")  # the store's test split: no test collection
    rows, _ = be.baseline_rows(d, _cup_diameter(data_dir), 2000, 0)
    say(f"[{name}] {len(d.z)} test pokes in {len(np.unique(d.episodes))} episodes; raw sensor "
        f"{rows['sls_raw']['rmse_mm']:.1f} mm, GF/BC {rows['sls_gf_bc']['rmse_mm']:.1f} mm")
    errors, models, stud, bands = {}, [], {}, {}
    for meta in Registry(data_dir).versions():
        key = f"{meta['version']}"
        p = be.predict_test(d, str(data_dir / "registry" / key / "model.pt"), "cpu")
        err = (p["z_hat"] - p["z"]) * 1000
        m = be.with_interval(point_metrics(p["z_hat"], p["z"]), err, d.episodes, 2000, 0)
        models.append({"version": key, **m, "promoted": meta.get("promoted")})
        errors[key], stud[key] = err, (p["z_hat"] - p["z"]) / np.sqrt(p["v_hat"])
        bands[key] = be.discard_bands(d, [p], 2000, 0)
        say(f"[{name}] model {key}: {m['rmse_mm']:.1f} mm")
    results = be.clean({"datasets": {name: rows}, "meta": {"store": str(data_dir), "test_picks": len(d.z),
                                                            "test_episodes": int(len(np.unique(d.episodes))), "models": models}})
    figs = []
    if errors:
        fig_dir = out / "figures"
        fig_dir.mkdir(parents=True, exist_ok=True)
        raw = (at_points(d.test.depths, d.test.g) - d.z) * 1000
        figs = [signed_error_histograms({"sensor raw": raw, **errors}, fig_dir / "errors.png", f"{name}: signed test errors"),
                discard_band_figure(bands, fig_dir / "discard.png", f"{name}: data-discard curves"),
                qq_figure(stud, fig_dir / "qq.png", f"{name}: studentised residuals")]
    notes = [f"model {m['version']}: test RMSE {m['rmse_mm']:.1f} mm [{_mm(m['rmse_ci_mm'][0])}, {_mm(m['rmse_ci_mm'][1])}], "
             f"MAE {m['mae_mm']:.1f} mm (n={m['n']} in {m['episodes']} episodes)" for m in results["meta"]["models"]] \
        or ["the registry holds no model yet: only the sensor baselines are reported"]
    write_report(out, results, {name: figs}, notes)
    return results


def _cup_diameter(data_dir: Path) -> float:
    from model.baselines import CUP_DIAMETER_M
    return CUP_DIAMETER_M  # a store does not record its gripper; the default is gripper.cup_diameter's
