"""`cell benchmark`'s data: stores collected by the real collection daemon on the simulated cell.

Per item set: the training collections (`DIR/data/<set>`, and `<set>_c1`, ... with more than one
collection seed), whose stored train split is read for training and validation, and a test collection
(`DIR/data/<set>_test`) of its own sim seed, every usable poke of which is a test poke: the training
stores' own test episodes are never read for the report. Episodes are bin fills; the test collection runs
until it has both `test_picks` usable pokes and `test_episodes` episodes (the bootstrap resamples
episodes, so their number is what gives an interval its power).

Learning-curve points train on a prefix of the training stores: `prefix_stores` copies the first pokes
of each (their stored train split, in collection order) into a store of their own, so that `model.train`
runs on them unchanged.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from cell.config import parse_config
from cell.evaluation import ROOT
from settings.yaml_read import read_yaml

COLLECTION_SEED_STRIDE = 100_003  # sim seed of training collection k: seed + k * stride (resumes add the pokes held)
TEST_SEED_OFFSET = 7_000_001  # sim seed of the test collection: seed + offset


def made_here(d: Path, by: str = "benchmark") -> Path:
    """The marker beside directory `d` saying a benchmark (or `by`: an export) made it (beside, not in: a store
    refuses foreign files)."""
    return d.parent / f".{d.name}.made-by-{by}"


def fresh_dir(d: Path) -> Path:
    """`d`, empty and marked as the benchmark's. An existing `d` is emptied only if a benchmark made it (its
    `made_here` marker): anything else is refused untouched, since a benchmark deletes only what it made."""
    d = Path(d)
    if d.exists():
        if not made_here(d).is_file():
            raise FileExistsError(f"{d} exists and no benchmark made it (no {made_here(d).name} beside it): move it "
                                  "away or choose another --out")
        shutil.rmtree(d)
    d.parent.mkdir(parents=True, exist_ok=True)
    made_here(d).write_text("made by a benchmark, which may empty the directory on a rerun\n")
    d.mkdir()
    return d


def bench_out(d: Path, by: str = "benchmark") -> Path:
    """`d` as a resumable benchmark run's output directory (or `by`'s: an export's): made and marked when absent or
    empty, reused when a benchmark made it. A directory holding anything else is refused untouched: the run writes
    results.json, report.md and figures into it, over whatever files of those names it holds."""
    d = Path(d)
    if not made_here(d, by).is_file():
        if d.exists() and (not d.is_dir() or any(d.iterdir())):
            raise FileExistsError(f"{d} exists and no {by} made it (no {made_here(d, by).name} beside it): move it "
                                  "away or choose another --out")
        d.mkdir(parents=True, exist_ok=True)
        made_here(d, by).write_text(f"made by a {by}, which may empty the directory on a rerun\n")
    return d


def item_file(name: str) -> Path:
    return ROOT / "config" / "items" / f"{name}.yaml"


def sim_config(preset, items: Path, data_dir: Path, seed: int):
    d = read_yaml(ROOT / "config" / "sim.yaml")
    px = preset.camera_px
    f = 135.0 * px / 128
    d["camera"].update(width=px, height=px, intrinsics={"fx": f, "fy": f, "ppx": (px - 1) / 2, "ppy": (px - 1) / 2})
    d["cell"].update(id=f"bench-{items.stem}", data_dir=str(data_dir))
    d["retrain"]["enabled"] = False
    # Few items per bin fill and a reset after each swap: short episodes, so that a test collection of a few
    # hundred pokes holds the 20 or more episodes its intervals resample.
    d["sim"].update(items=[str(items)], n_items=list(preset.n_items), seed=seed, auto_reset_after_swaps=1)
    d["policy"]["seed"] = seed
    d["arm"]["reuse_after_miss"] = 0  # one frame per poke, as the paper's data (the closed-loop bench sets its own)
    return parse_config(d, f"benchmark:{items.stem}")


@dataclass(frozen=True)
class Collection:
    """One store to fill: `picks` records (training), or `picks` usable pokes in `min_episodes` episodes (test)."""

    name: str  # the item set
    items: Path
    data_dir: Path
    picks: int
    seed: int
    min_episodes: int = 0
    role: str = "train"  # train | test (for messages)


def training_dirs(out: Path, name: str, collections: int) -> list[Path]:
    return [out / "data" / (name if k == 0 else f"{name}_c{k}") for k in range(collections)]


def test_dir(out: Path, name: str) -> Path:
    return out / "data" / f"{name}_test"


def plan(preset, sets: dict[str, Path], out: Path, seed: int) -> list[Collection]:
    """Every store the benchmark needs: per item set its training collections and its test collection."""
    jobs = []
    for name, items in sets.items():
        total = preset.picks.get(name, max(preset.picks.values()))
        dirs = training_dirs(out, name, preset.collections)
        for k, d in enumerate(dirs):
            jobs.append(Collection(name, items, d, math.ceil(total / len(dirs)), seed + k * COLLECTION_SEED_STRIDE))
        jobs.append(Collection(name, items, test_dir(out, name), preset.test_picks, seed + TEST_SEED_OFFSET,
                               preset.test_episodes, "test"))
    return jobs


def store_counts(data_dir: Path, exclude_reasons=None) -> tuple[int, int, int]:
    """(records, usable pokes, episodes holding usable pokes) of a store; zeros where there is none yet."""
    from model.data import DEFAULT_EXCLUDE, read_records
    from store import Store
    if not (data_dir / "store.sqlite").exists():
        return 0, 0, 0
    with Store.open(data_dir, readonly=True) as s:
        n = len(s)
    recs = read_records(data_dir, None, exclude_reasons=DEFAULT_EXCLUDE if exclude_reasons is None else exclude_reasons)
    return n, len(recs), len({r["episode"] for r in recs})


def collect(preset, name: str, items: Path | None, data_dir: Path, seed: int, say, want: int | None = None,
            min_episodes: int = 0, role: str = "train") -> None:
    """Fill `data_dir` to `want` records (default: the preset's picks for `name`); with `min_episodes`, top
    it up until it also holds that many usable pokes and episodes (a test collection). Reuses what is there."""
    want = preset.picks.get(name, max(preset.picks.values())) if want is None else want
    label = f"[{name}{'' if role == 'train' else ' ' + role}]"
    t0, rounds = time.monotonic(), 0
    while True:
        have, usable, episodes = store_counts(data_dir)
        if min_episodes:
            missing = max(want - usable, 0)
            if episodes < min_episodes:  # about one episode's worth of pokes per episode still missing
                per_episode = usable / episodes if episodes else 25
                missing = max(missing, math.ceil(per_episode * (min_episodes - episodes + 1)))
        else:
            missing = want - have
        if missing <= 0:
            if rounds == 0:
                say(f"{label} {have} pokes already collected" + (f" ({usable} usable, {episodes} episodes)" if min_episodes else ""))
            else:
                say(f"{label} collected to {have} pokes ({usable} usable, {episodes} episodes) in {time.monotonic() - t0:.0f} s")
            return
        if rounds >= 6:
            raise RuntimeError(f"{data_dir}: {usable} usable pokes in {episodes} episodes after {rounds} rounds "
                               f"of collection, want {want} in {min_episodes}")
        _run_daemon(preset, name, items, data_dir, seed + have, missing, say, label)
        rounds += 1


def _run_daemon(preset, name, items, data_dir: Path, seed: int, picks: int, say, label: str) -> None:
    import threading

    from cell.daemon import Daemon
    cfg = sim_config(preset, items, data_dir, seed)
    t0 = time.monotonic()
    say(f"{label} collecting {picks} pokes on the simulated cell ({items.name}, sim seed {seed})")
    with open(os.devnull, "w") as quiet:
        daemon = Daemon(cfg, data_dir=data_dir, max_picks=picks, status_stream=quiet)
        done = threading.Event()

        def report():
            while not done.wait(30):
                say(f"{label}   {daemon.session_picks}/{picks} pokes ({time.monotonic() - t0:.0f} s)")
        threading.Thread(target=report, daemon=True).start()
        try:
            daemon.run()
        finally:
            done.set()


_messages = None  # a worker's queue back to the parent (set by _worker_init)


def _worker_init(messages) -> None:
    global _messages
    _messages = messages


def _collect_job(preset, job: Collection) -> None:
    """One collection in a worker process; its messages go back through the queue."""
    collect(preset, job.name, job.items, job.data_dir, job.seed, _messages.put, job.picks, job.min_episodes, job.role)


def collect_all(preset, jobs: list[Collection], say) -> None:
    """Run the collections, `preset.workers` at a time in spawned processes (each simulation is one thread),
    the largest first; one at a time here with a single worker."""
    workers = min(preset.workers, os.cpu_count() or 1, len(jobs))
    if workers <= 1:
        for j in jobs:
            collect(preset, j.name, j.items, j.data_dir, j.seed, say, j.picks, j.min_episodes, j.role)
        return
    import multiprocessing
    import threading

    from cell.evaluation.worker_pool import worker_pool

    messages = multiprocessing.get_context("spawn").Queue()  # no Manager process, which a killed parent would orphan

    def relay():  # the workers' messages, until the None put after the last collection
        for msg in iter(messages.get, None):
            say(msg)
    relay_thread = threading.Thread(target=relay, daemon=True)
    relay_thread.start()
    try:
        with worker_pool(workers, _worker_init, (messages,)) as pool:
            futures = [pool.submit(_collect_job, preset, j) for j in sorted(jobs, key=lambda j: -j.picks)]
            for f in futures:
                f.result()
    finally:
        messages.put(None)
        relay_thread.join()


# ---------------------------------------------------------------------------------- learning curve
def prefix_stores(roots: list[Path], pokes: int, out: Path, exclude_reasons) -> list[Path]:
    """Stores holding the first `pokes` usable stored-train pokes of `roots` together (each root in
    proportion to its size, in collection order), copied into `out/<i>` (without the simulator's
    ground-truth images, which training does not read). Reuses copies of the same size."""
    from model.data import read_records
    from store import Store, StoreReader
    per_root = [read_records(r, "trainval", exclude_reasons=exclude_reasons) for r in roots]
    total = sum(len(p) for p in per_root)
    if pokes > total:
        raise ValueError(f"a learning-curve point of {pokes} pokes, but the stores hold {total}")
    shares = [len(p) * pokes // total for p in per_root]
    shares[0] += pokes - sum(shares)
    dirs = []
    for i, (root, recs, k) in enumerate(zip(roots, per_root, shares, strict=True)):
        d = out / str(i)
        dirs.append(d)
        if (d / "store.sqlite").exists() and made_here(d).is_file():
            with Store.open(d, readonly=True) as s:
                if len(s) == k:
                    continue
        fresh_dir(d)  # an interrupted copy is copied afresh
        keep = {r["id"] for r in recs[:k]}
        with StoreReader.open(root) as src, Store.open(d, cell_id=f"prefix-{Path(root).name}") as dst:
            for rec in src.records(split="train"):
                if rec.row["id"] in keep:
                    poke = rec.poke()
                    poke.gt_depth = poke.gt_seg = None
                    dst.append(poke)
    return dirs
