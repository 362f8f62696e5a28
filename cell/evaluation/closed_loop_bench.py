"""Issue 15's measurements of the closed loop (bench/closed_loop.py prints them as one table).

1. Cell time per poke on the simulated cell at config/ur5e_realsense.yaml's speeds and accelerations, the slow
   descent (descent.approach.guided false) against the depth-guided approach, per item set, with a model trained on
   random pokes of that set: the median simulated seconds per poke each way and their ratio, and over the guided
   pokes the overshoots (contacts above the stand-off at fast speed, as the loop counts them and as the labels
   show them), the fallbacks by reason and the labels' RMSE against the sim's ground truth (`gt_z_cam`). Both
   runs check for empty bins by the sensor's depth, so that the approach alone differs (a poorly trained model's
   z-hat can call every bin empty, and the loop then swaps bins for ever); the model's check is measured in 4.
   The two runs' pokes go where each run's world sent the policy, so their ratio mixes the approach's gain with
   the points chosen; a third run replays the slow run's decisions (empty-bin verdicts and grasps) with the guided
   approach on the same sim seed (cell/evaluation/closed_loop_pairs.py): the ratio at the same points, paired.
2. The same through the real UR driver (ur_rtde) against the UR emulator, in wall-clock seconds (real time),
   slow and guided pokes alternating in blocks on one connection so that both see the same piles.
3. Learning curves on adversarial items, random against uncertainty-led poking, from the same seed: stages of
   pokes collected in one store per policy; before each later stage the uncertainty-led run retrains on what it
   has and collects the next stage with that model. At each stage a model is trained on the stage's pokes and
   scored on one common, separately seeded test collection, against the best sensor baseline fitted on the same
   pokes (cell.evaluation.bench_eval); the crossing is model.stats' (DbP's interval wholly below the baseline's).
4. The false-"empty" rate of the empty-bin check by the sensor's depth and by the model's, on adversarial bins
   (cell.evaluation.empty_eval), with Wilson 95 % intervals.

Every stage keeps what it made under OUT (stores, models, per-run results), and a rerun reuses what is finished.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cell.config import get_dotted, set_dotted
from cell.evaluation.bench_collect import ROOT, TEST_SEED_OFFSET, bench_out, fresh_dir, item_file, sim_config
from cell.evaluation.closed_loop_runs import (  # noqa: F401  (the bench's public names: tests and bench/ import them here)
    GroundTruthOracle,
    LoopRun,
    drive,
    guided_count,
    label_rmse_mm,
    overshot_by_label,
    poke_summary,
    run_sim_loop,
    summarise,
    wilson,
)
from settings.yaml_read import read_yaml

REAL_CELL = ROOT / "config" / "ur5e_realsense.yaml"
UR_EMULATOR_CONFIG = ROOT / "config" / "sim_ur.yaml"
# What the real cell's file sets about how fast the cell moves (dotted paths; those it does not set keep sim.yaml's).
SPEED_KEYS = ("safety.max_speed", "safety.max_acceleration", "safety.max_joint_speed", "safety.max_descent_speed",
              "safety.max_approach_speed", "descent.speed", "descent.approach.speed", "gripper.seal_wait_s",
              "arm.reuse_after_miss", "arm.reuse_radius")
SETS = ("consumer", "adversarial")


@dataclass(frozen=True)
class Mode:
    """The sizes of one run. `camera_px` and `n_items` are what cell.evaluation.bench_collect.sim_config reads."""

    name: str
    camera_px: int = 128  # simulated sensor (square)
    n_items: tuple[int, int] = (6, 10)  # items per bin fill
    model_pokes: int = 2000  # random pokes per item set that the timing runs' model is trained on
    model_train: dict = field(default_factory=dict)  # over config/sim.yaml's training section
    slow_pokes: int = 300  # pokes of the slow-descent run per item set
    guided_pokes: int = 1000  # the guided run goes on until this many pokes were guided ...
    max_guided_run: int = 3000  # ... or it has made this many pokes (consumer: ~2,400 at 43 % guided)
    emulator_pokes: int = 50  # each way, alternating in blocks of EMULATOR_BLOCK
    stages: tuple[int, ...] = (125, 250, 500, 1000)  # learning-curve pokes collected
    curve_train: dict = field(default_factory=dict)  # the curve's models (small, 32 px: cell.evaluation.benchmark's smoke)
    curve_epoch_cap: float = 2.0  # a smaller stage trains up to this many times the epochs (towards equal steps)
    test_picks: int = 400  # the learning curve's test collection: usable pokes, at least ...
    test_episodes: int = 20  # ... in this many episodes
    empty_bins: int = 100  # adversarial piles (and as many empty bins) for the false-empty rates
    items_per_bin: int = 2
    bootstrap: int = 2000


SMOKE_TRAIN = dict(backbone="small", image_size=32, epochs=8, batch_size=32, lr=3e-3, num_workers=0, cache="always",
                   warmup_epochs=2, eval_every=8)
MODES = {
    "full": Mode("full", model_train=dict(num_workers=0, cache="always", lr=3e-3, eval_every=2),
                 curve_train=SMOKE_TRAIN),
    # Indicative figures in a fraction of full's time (docs/measurements.md): half the model's pokes and a fifth of
    # the guided ones.
    "medium": Mode("medium", model_pokes=1000, model_train=dict(num_workers=0, cache="always", lr=3e-3, epochs=10,
                                                                eval_every=2),
                   slow_pokes=100, guided_pokes=200, max_guided_run=400, emulator_pokes=20, stages=(125, 250, 500),
                   curve_train=SMOKE_TRAIN, test_picks=300, test_episodes=15, empty_bins=40),
    "quick": Mode("quick", camera_px=64, n_items=(4, 6), model_pokes=60,
                  model_train=dict(image_size=32, epochs=2, num_workers=0, cache="always", lr=3e-3, eval_every=2,
                                   min_train=8),
                  slow_pokes=10, guided_pokes=10, max_guided_run=20, emulator_pokes=5, stages=(40, 80),
                  curve_train={**SMOKE_TRAIN, "epochs": 2, "warmup_epochs": 0, "eval_every": 2, "min_train": 8},
                  test_picks=40, test_episodes=4, empty_bins=4, bootstrap=200),
}


# ------------------------------------------------------------------------------------------- configs
def real_speeds(path: Path = REAL_CELL) -> dict[str, Any]:
    """The speeds, accelerations and seal wait config/ur5e_realsense.yaml sets (SPEED_KEYS), by dotted path."""
    d = read_yaml(path)
    return {k: v for k in SPEED_KEYS if (v := get_dotted(d, k)) is not None}


def loop_dict(d: dict, *, guided: bool, kind: str = "random", speeds: bool = True) -> dict:
    """`d` (a config as a dict) at the real cell's speeds, with the approach guided or not and the policy `kind`."""
    if speeds:
        for k, v in real_speeds().items():
            set_dotted(d, k, v)
    set_dotted(d, "descent.approach.guided", bool(guided))
    if not guided:  # today's slow path, as issue 15 measured it: a fresh frame for every poke
        set_dotted(d, "arm.reuse_after_miss", 0)
    set_dotted(d, "policy.kind", kind)
    set_dotted(d, "retrain.enabled", False)
    return d


def sim_loop_config(mode: Mode, items: Path, data_dir: Path, seed: int, *, guided: bool, kind: str = "random",
                    speeds: bool = True, overrides: dict[str, Any] | None = None):
    """cell.evaluation.bench_collect.sim_config's simulated cell, through `loop_dict`, then `overrides` (dotted paths)."""
    from cell.config import parse_config
    base = sim_config(mode, items, data_dir, seed)
    d = loop_dict(base.model_dump(mode="json", exclude_unset=True), guided=guided, kind=kind, speeds=speeds)
    for k, v in (overrides or {}).items():
        set_dotted(d, k, v)
    return parse_config(d, f"closed-loop:{items.stem}")


def train_dict(mode: Mode, seed: int) -> dict:
    """The timing runs' model: config/sim.yaml's training section with the mode's changes."""
    d = read_yaml(ROOT / "config" / "sim.yaml")["training"]
    return {**d, **mode.model_train, "seed": seed, "device": "auto"}


# ---------------------------------------------------------------------------------- an oracle model
def _saved(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _save(path: Path, data: dict) -> dict:
    from cell.evaluation.bench_eval import clean
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(clean(data), indent=1, default=str))
    tmp.replace(path)
    return clean(data)


# ---------------------------------------------------------------------------------------- the bench
class ClosedLoopBench:
    def __init__(self, mode: Mode, out: Path, seed: int = 0, say: Callable[[str], None] = print,
                 emulator: bool = True):
        self.mode, self.out, self.seed, self.say, self.emulator = mode, bench_out(Path(out)), seed, say, emulator
        self.t0 = time.monotonic()
        self.models: dict[str, dict] = {}
        self.timings: dict[str, dict] = {}

    def log(self, msg: str) -> None:
        self.say(f"[{time.monotonic() - self.t0:5.0f} s] {msg}")

    def run(self) -> dict:
        results: dict[str, Any] = {"mode": asdict(self.mode), "seed": self.seed, "speeds": real_speeds()}
        for name in SETS:
            self.models[name] = self.train_model(name)
        results["models"] = self.models
        for name in SETS:
            self.timings[name] = self.timing(name)
        results["sim"] = self.timings
        results["emulator"] = self.emulator_run() if self.emulator else None
        results["learning_curve"] = self.learning_curves()
        results["false_empty"] = self.false_empty()
        results["figures"] = self.figures(results)
        results["seconds"] = time.monotonic() - self.t0
        return _save(self.out / "results.json", results)

    def figures(self, results: dict) -> dict:
        """OUT/figures: the guided runs' stand-off audit, and the learning curves (cell/evaluation/closed_loop_figures.py)."""
        from cell.evaluation.closed_loop_figures import policy_curves_figure, standoff_audit_figure
        fig_dir = self.out / "figures"
        audit = standoff_audit_figure({name: self.out / "loop" / f"{name}_guided" for name in SETS},
                                      fig_dir / "standoff_audit.png", f"guided pokes, {self.mode.name} mode, seed {self.seed}")
        curves = policy_curves_figure(results["learning_curve"], fig_dir / "learning_curves.png",
                                      "adversarial items: random against uncertainty-led poking")
        self.log(f"figures: {fig_dir}")
        return {"standoff_audit": audit, "paths": [str(fig_dir / "standoff_audit.png"), str(curves)]}

    # ----------------------------------------------------------------------------- 1. timing in sim
    def predictor(self, name: str):
        from model.inference import Predictor
        return Predictor.load(self.models[name]["model"], device="cpu")

    def train_model(self, name: str) -> dict:
        """Random pokes of item set `name` (cell.evaluation.bench_collect.collect: the collection daemon) and a model on them."""
        from cell.evaluation.bench_collect import collect
        from cell.evaluation.bench_fit import run_job
        data = self.out / "data" / name
        collect(self.mode, name, item_file(name), data, self.seed, self.log, want=self.mode.model_pokes)
        t0, tc = time.monotonic(), train_dict(self.mode, self.seed)
        self.log(f"[{name}] training the model ({tc['backbone']}, {tc['image_size']} px, {tc['epochs']} epochs; "
                 "reused if trained already)")
        res = run_job("dbp", (str(data),), tc, self.out / "models" / name, None)
        m = res["metrics"]
        self.log(f"[{name}] model on {self.mode.model_pokes} random pokes: validation {_mm(m.get('val_rmse_mm'))} mm "
                 f"(n={m.get('val_n')}, {'reused' if res.get('reused') else f'{time.monotonic() - t0:.0f} s'})")
        return {"model": res["model"], "pokes": self.mode.model_pokes, "val_rmse_mm": m.get("val_rmse_mm"),
                "train_n": m.get("train_n"), "val_n": m.get("val_n")}

    def timing(self, name: str) -> dict:
        """The slow and the guided run on item set `name`, from the same sim seed, with the set's model, each with
        its own policy's choices (end to end); then the slow run's decisions replayed with the guided approach
        ("paired": the same points, cell/evaluation/closed_loop_pairs.py), so that the approach's gain stands apart
        from where the policy sent the arm."""
        from cell.evaluation.closed_loop_pairs import Tape, paired_speedup, ratio_interval, record, replay
        out, m = {}, self.mode
        out["max_force"] = float(sim_config(m, item_file(name), self.out / "loop", self.seed).safety.max_force)  # N
        tape_path = self.out / "loop" / f"{name}_slow_tape.json"
        fresh_slow = False  # a slow run made here: the paired run replays its tape, not an older one's
        for way in ("slow", "guided", "paired"):
            path = self.out / "loop" / f"{name}_{way}.json"
            reusable = {"slow": tape_path.exists(), "guided": True, "paired": not fresh_slow}[way]
            if (done := _saved(path)) is not None and reusable:
                self.log(f"[{name} {way}] reused {path}")
                out[way] = done
                continue
            data = fresh_dir(self.out / "loop" / f"{name}_{way}")
            # The sensor's empty-bin check in both: the approach alone differs (the model's check is measured in 4.,
            # and a poorly trained model's calls every bin empty).
            # The paired run replays the slow run's frames' decisions: the approach alone, each poke its own frame.
            over = {"empty_bin.source": "sensor", **({"arm.reuse_after_miss": 0} if way == "paired" else {})}
            cfg = sim_loop_config(m, item_file(name), data, self.seed + 11, guided=way != "slow", overrides=over)
            stop = None
            if way == "slow":
                tape, want = Tape(), m.slow_pokes
                setup = lambda loop, tape=tape: record(loop, tape)  # noqa: E731
                self.log(f"[{name} slow] {want} pokes on the simulated cell")
            elif way == "guided":
                want, setup = m.max_guided_run, None
                stop = lambda pokes: guided_count(pokes) >= m.guided_pokes  # noqa: E731
                self.log(f"[{name} guided] up to {want} pokes on the simulated cell, until {m.guided_pokes} are guided")
            else:
                tape, slow = Tape.load(tape_path)
                want = len(tape.grasps())
                setup = lambda loop, tape=tape: replay(loop, tape)  # noqa: E731
                stop = lambda pokes, tape=tape: tape.pos >= len(tape.events)  # noqa: E731
                self.log(f"[{name} paired] the slow run's {want} grasps again, guided, on the same sim seed")
            run = run_sim_loop(cfg, data, want, self.predictor(name), f"{name}-model", self.log, f"[{name} {way}]", stop,
                               setup)
            s = summarise(run)
            if way == "slow":
                tape.save(tape_path, pokes=run.pokes)
                fresh_slow = True
            elif way == "paired":
                s["pairs"] = paired_speedup(slow["pokes"], run.pokes, m.bootstrap, self.seed)
            out[way] = _save(path, s)
            self.log(f"[{name} {way}] {s['n']} pokes, median {_num(s['median_s'], '.2f')} s of cell time, "
                     f"{s['guided']} guided, {s['overshoots']} overshoots")
        out["speedup"] = _ratio(out["slow"]["median_s"], out["guided"]["median_s"])
        out["speedup_ci"] = ratio_interval(out["slow"].get("cell_s_per_poke") or [], out["guided"].get("cell_s_per_poke") or [],
                                           paired=False, n_boot=m.bootstrap, seed=self.seed)
        return out

    # ------------------------------------------------------------------------------ 2. the emulator
    def emulator_run(self) -> dict:
        path = self.out / "emulator" / "results.json"
        if (done := _saved(path)) is not None:
            self.log(f"[emulator] reused {path}")
            return done
        n = self.mode.emulator_pokes
        self.log(f"[emulator] {n} slow and {n} guided pokes, alternating in blocks of {EMULATOR_BLOCK}, through ur_rtde against the UR emulator "
                 "(real time)")
        runs = run_emulator(fresh_dir(self.out / "emulator" / "run"), 2 * n, self.predictor("consumer"), "consumer-model",
                            self.log)
        res = {way: summarise(run) for way, run in runs.items()}
        res["speedup"] = _ratio(res["slow"]["median_wall_s"], res["guided"]["median_wall_s"])
        self.log(f"[emulator] median wall s/poke slow {_num(res['slow']['median_wall_s'], '.2f')}, guided "
                 f"{_num(res['guided']['median_wall_s'], '.2f')}")
        return _save(path, res)

    # --------------------------------------------------------------------------- 3. learning curves
    def learning_curves(self) -> dict:
        from cell.evaluation import bench_eval as be
        from cell.evaluation.bench_collect import collect
        from model.stats import learning_curve_crossing
        m, name = self.mode, "adversarial"
        items = item_file(name)
        test = self.out / "curve" / "test"
        collect(m, name, items, test, self.seed + TEST_SEED_OFFSET, self.log, want=m.test_picks,
                min_episodes=m.test_episodes, role="test")
        cup = float(sim_config(m, items, test, self.seed).gripper.cup_diameter)
        out: dict[str, Any] = {"stages": list(m.stages), "test_store": str(test)}
        for kind in ("random", "uncertainty"):
            root = self.out / "curve" / kind
            store, model, points = root / "store", None, []
            for n in m.stages:
                # The same empty-bin check for both (the sensor's): the policies alone differ.
                cfg = sim_loop_config(m, items, store, self.seed + _held(store), guided=False, kind=kind, speeds=False,
                                      overrides={"empty_bin.source": "sensor"})
                if _held(store) < n:
                    self.log(f"[curve {kind}] collecting to {n} pokes" + (" with the last stage's model" if model else ""))
                    run_sim_loop(cfg, store, n, model, f"stage-{points[-1]['pokes']}" if model else None, self.log,
                                 f"[curve {kind}]")
                result, roots = self.stage_model(kind, store, n, cfg.training.exclude_reasons)
                d = be.load_set(name, roots, test, cfg.training.exclude_reasons)
                rows, preds = be.baseline_rows(d, cup, m.bootstrap, self.seed)
                best, _ = be.best_baseline(rows, len(d.train.z), be.n_val(d))
                p = be.predict_test(d, result["model"], "cpu")
                point = be.curve_point(d, n, result, p, rows[best], preds[best], m.bootstrap, self.seed)
                point.update(best=best, test_n=len(d.z), test_episodes=int(len(np.unique(d.episodes))),
                             policies=_policies(store, n))
                points.append(point)
                self.log(f"[curve {kind}] {n} pokes: DbP RGB-D {point['dbp'][0]:.1f} mm "
                         f"[{point['dbp'][1]:.1f}, {point['dbp'][2]:.1f}], {best} {point['baseline'][0]:.1f} mm "
                         f"[{point['baseline'][1]:.1f}, {point['baseline'][2]:.1f}] (test n={len(d.z)})")
                from model.inference import Predictor
                model = Predictor.load(result["model"], device="cpu") if kind == "uncertainty" else None
            crossing = learning_curve_crossing({p["pokes"]: p["dbp"] for p in points},
                                               {p["pokes"]: p["baseline"] for p in points})
            out[kind] = {"points": points, "crossing_pokes": crossing}
        return out

    def stage_model(self, kind: str, store: Path, n: int, exclude) -> tuple[dict, list[Path]]:
        """A model trained on the first `n` pokes of `store` (a copy of their usable train pokes: later stages add
        to the store, and a rerun must train on the same pokes)."""
        from cell.evaluation.bench_collect import prefix_stores
        from cell.evaluation.bench_fit import run_job
        from model.data import read_records
        m = self.mode
        ids = _record_ids(store)
        usable = read_records(store, "trainval", max_id=ids[n - 1], exclude_reasons=exclude)
        roots = prefix_stores([store], len(usable), self.out / "curve" / f"{kind}_{n}", exclude)
        cfg = {**m.curve_train, "seed": self.seed, "device": "auto"}
        scale = max(1.0, min(m.curve_epoch_cap, max(m.stages) / n))
        cfg.update(epochs=max(1, round(cfg.get("epochs", 8) * scale)),
                   warmup_epochs=round(cfg.get("warmup_epochs", 0) * scale))
        cfg["eval_every"] = cfg["epochs"]
        self.log(f"[curve {kind}] training on the first {n} pokes ({len(usable)} usable, {cfg['epochs']} epochs; reused "
                 "if trained already)")
        res = run_job("dbp", tuple(str(r) for r in roots), cfg, self.out / "models" / f"curve_{kind}_{n}", None)
        return res, roots

    # ----------------------------------------------------------------------------- 4. false empties
    def false_empty(self) -> dict:
        from cell.evaluation.empty_eval import false_empty_rates
        path = self.out / "false_empty.json"
        if (done := _saved(path)) is not None:
            self.log(f"[false empty] reused {path}")
            return done
        m, name = self.mode, "adversarial"
        cfg = sim_loop_config(m, item_file(name), self.out / "false_empty_cell", self.seed + 23, guided=False)
        self.log(f"[false empty] {m.empty_bins} adversarial piles of {m.items_per_bin} items and {m.empty_bins} empty bins")
        r = false_empty_rates(cfg, self.predictor(name), m.empty_bins, m.items_per_bin, seed=self.seed + 23)
        for who in ("sensor", "model"):
            r[who]["false_empty_ci"] = list(wilson(r[who]["false_empty_n"], r["n_full"]))
            r[who]["false_full_ci"] = list(wilson(r[who]["false_full_n"], r["n_empty"]))
        return _save(path, r)


EMULATOR_BLOCK = 10  # pokes each way in a row: a guided block's misses leave frames for its next pokes (arm.reuse_*;
# on a reused frame: 40 % of guided-block pokes in blocks of 5, 46 % in blocks of 10, 54 % in the sim's guided run)


def _emulator_way(done: int) -> str:
    return "guided" if (done // EMULATOR_BLOCK) % 2 else "slow"


def run_emulator(data_dir: Path, pokes: int, predictor, version: str, say: Callable[[str], None]) -> dict[str, LoopRun]:
    """Pokes through drivers.ur (ur_rtde) against the UR emulator's bin world at the real cell's speeds, slow and
    guided alternating in blocks of EMULATOR_BLOCK on one loop (one connection, the same piles), in real time:
    {"slow": run, "guided": run}."""
    from cell.config import load_config
    from cell.hardware import build_hardware
    from cell.loop import PickLoop
    from sim_drivers.ur_emulator.testing import EmulatorProcess
    from store import Store
    cfgs = {}
    for way in ("slow", "guided"):
        d = loop_dict(read_yaml(UR_EMULATOR_CONFIG), guided=way == "guided")
        d["cell"]["data_dir"] = str(data_dir / "store")
        d["empty_bin"]["source"] = "sensor"  # as in the sim's timing runs: the approach alone differs
        path = data_dir / f"{way}.yaml"
        path.write_text(yaml.safe_dump(d))
        cfgs[way] = load_config(path)
    with EmulatorProcess(data_dir / "slow.yaml", world="bins", log=data_dir / "emulator.log"):
        hw = build_hardware(cfgs["slow"])
        hw.connect()
        try:
            with Store.open(data_dir / "store", cell_id=cfgs["slow"].cell.id) as store:
                loop = PickLoop(cfgs["slow"], hw, store)
                loop.use_model(predictor, version)
                loop.new_episode("A")
                loop.start_motion()

                def alternate(done: int) -> None:  # the approach's settings are read per poke (plan_approach)
                    loop.cfg = cfgs[_emulator_way(done)]
                run = drive(loop, hw, pokes, say, "[emulator]", before_attempt=alternate)
        finally:
            hw.close()
    split = {"slow": [], "guided": []}
    for i, p in enumerate(run.pokes):
        split[_emulator_way(i)].append(p)
    return {way: LoopRun(ps, 0.0, run.clock_span, guided_count(ps),
                         sum(bool((p.get("approach") or {}).get("overshoot")) for p in ps), run.errors)
            for way, ps in split.items()}


# ------------------------------------------------------------------------------------------- helpers
def _held(store: Path) -> int:
    from store import Store
    if not (store / "store.sqlite").exists():
        return 0
    with Store.open(store, readonly=True) as s:
        return len(s)


def _record_ids(store: Path) -> list[int]:
    from store import StoreReader
    with StoreReader.open(store) as r:
        return [int(row["id"]) for row in r.rows(["id"])]


def _policies(store: Path, n: int) -> dict:
    """How the first `n` pokes of a store were chosen (poke.extra["policy"])."""
    from store import StoreReader
    with StoreReader.open(store) as r:
        rows = r.rows(["extra"], limit=n)
    return dict(Counter((row["extra"] or {}).get("policy") or "none" for row in rows))


def _ratio(a, b) -> float | None:
    return a / b if a is not None and b else None


def _num(x, fmt: str = ".1f") -> str:
    return "-" if x is None else format(x, fmt)


def _mm(x) -> str:
    return _num(x, ".1f")


def _label_rmse(summary: dict) -> str:
    """A run's label RMSE with its interval and n: 'x [lo, hi] (n=...)'."""
    lo, hi = summary.get("label_rmse_ci_mm") or (None, None)
    band = f" [{_mm(lo)}, {_mm(hi)}]" if lo is not None else ""
    return f"{_mm(summary.get('label_rmse_mm'))}{band} (n={summary.get('label_n', '-')})"


def _band(ci, pct: bool = False) -> str:
    """' [lo, hi]' of a ratio's interval (a share's in per cent), or nothing where there is none."""
    lo, hi = ci or (None, None)
    if lo is None or hi is None:
        return ""
    return f" [{_pct(lo)}, {_pct(hi)}]" if pct else f" [{lo:.2f}, {hi:.2f}]"


def _paired_cell(s: dict) -> str:
    p = (s.get("paired") or {}).get("pairs")
    if not p:
        return "-"
    return f"{_num(p['speedup'], '.2f')}x{_band(p.get('speedup_ci'))} (n={p['n']})"


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


# ---------------------------------------------------------------------------------------------- table
def _stale_cell(s: dict) -> str:
    st = s["guided"].get("frame_stale")
    if not st:
        return "-"
    return " / ".join(f"{_pct(st[k]['share'])}{_band(st[k]['ci'], pct=True)} (n={st[k]['n']})" for k in ("fresh", "reused"))


def _peak_cell(s: dict) -> str:
    def one(run: dict) -> str:
        q = run.get("peak_force_quantiles")
        return "-" if not q else f"{q['0.5']:.1f}, {q['0.99']:.1f}, {q['1.0']:.1f}"
    return f"{one(s['slow'])} / {one(s['guided'])}"


def table(r: dict) -> str:
    """The one table of a run's results (bench/closed_loop.py prints it)."""
    sim, em, lc, fe = r["sim"], r.get("emulator"), r["learning_curve"], r["false_empty"]
    sp = r["speeds"]
    rows: list[tuple[str, str, str, str]] = []

    def both(label, fn, target=""):
        rows.append((label, *(fn(sim[n]) for n in SETS), target))

    both("sim cell s/poke, slow descent (median, n)", lambda s: f"{_num(s['slow']['median_s'], '.2f')} (n={s['slow']['n']})")
    both("sim cell s/poke, guided approach (median, n)", lambda s: f"{_num(s['guided']['median_s'], '.2f')} (n={s['guided']['n']})")
    both("speed-up end to end, slow / guided run, each its own policy's points (medians [95 % CI])",
         lambda s: f"{_num(s['speedup'], '.2f')}x{_band(s.get('speedup_ci'))}", ">= 2x consumer")
    both("speed-up at the same points: slow / guided motion (medians [paired 95 % CI], n)", _paired_cell)
    both("  same points: cell s/poke slow / guided; descent s slow / guided (medians)",
         lambda s: "-" if not (p := (s.get("paired") or {}).get("pairs")) else
         f"{_num(p['median_slow_s'], '.2f')} / {_num(p['median_guided_s'], '.2f')}; "
         f"{_num(p['median_descent_slow_s'], '.2f')} / {_num(p['median_descent_guided_s'], '.2f')}")
    both("  same points: guided pokes; pairs ending alike (seal, stop, label within 5 mm), their speed-up",
         lambda s: "-" if not (p := (s.get("paired") or {}).get("pairs")) else
         f"{p['guided']}; {p['same_outcome']}/{p['n']}, {_num(p['speedup_same_outcome'], '.2f')}x"
         f"{_band(p.get('speedup_same_outcome_ci'))}")
    both("  guided pokes only (median s)", lambda s: _num(s["guided"]["median_s_guided_only"], ".2f"))
    both("  slow poke: descent / the rest (median s); bound at a 0 s descent",
         lambda s: f"{_num(s['slow'].get('median_descent_s'), '.2f')} / {_num(s['slow'].get('median_rest_s'), '.2f')}; "
                   f"{_num(_ratio(s['slow']['median_s'], s['slow'].get('median_rest_s')), '.2f')}x")
    both("  incl. bin swaps (mean s/poke, slow / guided)",
         lambda s: f"{_num(s['slow']['per_poke_with_swaps_s'], '.2f')} / {_num(s['guided']['per_poke_with_swaps_s'], '.2f')}")
    both("guided pokes (share of the guided run)", lambda s: f"{s['guided']['guided']} ({_pct(s['guided']['guided_share'])})",
         f"{r['mode']['guided_pokes']}")
    both("overshoots at fast speed: loop / by label / by sim truth",
         lambda s: f"{s['guided']['overshoots_fast']} / {s['guided']['overshoots_by_label']} / "
                   f"{_num(s['guided'].get('overshoots_by_truth'), 'd')}", "0")
    both("frames a miss left, reused (share of the guided run's pokes)",
         lambda s: f"{s['guided'].get('frames_reused', 0)} ({_pct(_ratio(s['guided'].get('frames_reused', 0), s['guided']['n']))})")
    both("  frame's truth at g over 5 mm off the surface met: fresh / reused frames [95 % CI]", _stale_cell,
         "reused as fresh")
    both("peak contact force by sim truth, slow / guided run: median, 99 %, max (N)", _peak_cell,
         f"max < {_num(sim[SETS[0]].get('max_force'), 'g')} N")
    both("fallbacks (share of the guided run's pokes)",
         lambda s: ", ".join(f"{k} {_pct(v['share'])}" for k, v in s["guided"]["fallbacks"].items()) or "none")
    both("label RMSE vs sim truth, slow / guided (mm)",
         lambda s: f"{_label_rmse(s['slow'])} / {_label_rmse(s['guided'])}")
    rows.append(("model: random pokes it learnt from, validation RMSE (mm)",
                 *(f"{r['models'][n]['pokes']}, {_mm(r['models'][n]['val_rmse_mm'])}" for n in SETS), ""))
    if em:
        rows.append(("UR emulator wall s/poke, slow / guided (median)",
                     f"{_num(em['slow']['median_wall_s'], '.2f')} / {_num(em['guided']['median_wall_s'], '.2f')} "
                     f"(n={em['slow']['n']}+{em['guided']['n']})", "-", ">= 50 pokes each"))
        rows.append(("UR emulator speed-up; guided pokes, overshoots", f"{_num(em['speedup'], '.2f')}x; "
                     f"{em['guided']['guided']}, {em['guided']['overshoots']}", "-", ""))
    for kind in ("random", "uncertainty"):
        pts = lc[kind]["points"]
        cross = lc[kind]["crossing_pokes"]
        rows.append((f"learning curve, {kind}: DbP / best sensor (mm)", "-",
                     "; ".join(f"{p['pokes']}: {p['dbp'][0]:.1f} / {p['baseline'][0]:.1f}" for p in pts), ""))
        rows.append((f"  {kind}: pokes to fall below the sensor", "-",
                     str(cross) if cross is not None else f"not within {max(lc['stages'])}", "< 1000"))
    for who in ("sensor", "model"):
        f = fe[who]
        lo, hi = f["false_empty_ci"]
        rows.append((f"false 'empty', {who} (95 % CI)", "-",
                     f"{_pct(f['false_empty'])} [{_pct(lo)}, {_pct(hi)}] ({f['false_empty_n']}/{fe['n_full']})", ""))
    head = (f"closed loop, {r['mode']['name']} mode, seed {r['seed']}: cell time at ur5e_realsense.yaml's speeds "
            f"(tool {sp.get('safety.max_speed')} m/s, {sp.get('safety.max_acceleration')} m/s^2, joints "
            f"{sp.get('safety.max_joint_speed')} rad/s, descent {sp.get('descent.speed')} m/s)")
    cols = ("measure", *SETS, "target")
    widths = [max(len(str(x[i])) for x in [cols, *rows]) for i in range(4)]
    line = lambda x: "  ".join(str(v).ljust(w) for v, w in zip(x, widths, strict=True)).rstrip()  # noqa: E731
    return "\n".join([head, line(cols), line(["-" * w for w in widths]), *map(line, rows)])
