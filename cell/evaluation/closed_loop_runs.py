"""Running the pick loop for the closed-loop bench (cell/evaluation/closed_loop_bench.py) and summarising a run: cell time and
descent time per poke, guidance, overshoots (the loop's count and the labels' own evidence), fallbacks, label quality.
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

STANDOFF_TOL_M = 1e-4  # a label this close to (or above) the stand-off was a contact in the fast part


class GroundTruthOracle:
    """A stand-in model for tests: the sim frame's ground-truth depth plus `bias` (m; positive: it predicts the
    surface deeper, i.e. lower, than it is), with sigma `sigma` everywhere. `attach(hw)` lets it see the frames'
    ground truth (a predictor is handed only rgb and depth)."""

    def __init__(self, bias: float = 0.0, sigma: float = 0.002):
        self.bias, self.sigma = float(bias), float(sigma)
        self._truth: dict[int, np.ndarray] = {}

    def attach(self, hw) -> None:
        read = hw.camera.read

        def remembering(*a, **k):
            frame = read(*a, **k)
            self._truth = {id(frame.rgb): np.asarray(frame.ground_truth["depth"], np.float32)}
            return frame
        hw.camera.read = remembering

    def predict(self, rgb, depth):
        gt = self._truth[id(rgb)]
        return gt + np.float32(self.bias), np.full(gt.shape, self.sigma ** 2, np.float32)


# ------------------------------------------------------------------------------------- driving a loop
@dataclass
class LoopRun:
    """What one run of the pick loop did: a summary per poke (`poke_summary`), and the cell's time."""

    pokes: list[dict]
    swap_seconds: float  # cell time of attempts that swapped bins instead of poking
    clock_span: float  # the cell clock from the first attempt to the end of the last
    guided: int  # the loop's own counters (LoopState)
    overshoots: int
    errors: list[str]


def poke_summary(poke) -> dict:
    """The fields of a stored poke the measurements read."""
    e = poke.extra
    return {"y": int(poke.y), "reason": poke.reason, "cmd": None if poke.cmd is None else [float(c) for c in poke.cmd],
            "z": float(poke.z), "z_cam": float(poke.z_cam),
            "gt_z_cam": None if poke.gt_z_cam is None else float(poke.gt_z_cam), "approach": e.get("approach"),
            "policy": e.get("policy"), "optical_class": e.get("optical_class"), "episode": int(poke.episode),
            # the sim's ground truth: where the rim first touches, and a force fault that stopped the probe early
            "gt_contact_z": e.get("contact_z"), "early_retract": bool(e.get("early_retract")),
            "peak_force": e.get("peak_force"),  # N, the sim's truth: the most the cup pushed on what it met
            "frame_reused": int(e.get("frame_reused") or 0), "frame_truth_mm": frame_truth_mm(poke)}


def frame_truth_mm(poke) -> float | None:
    """How far (mm, along the optical axis) the frame's true depth at the label's pixel g lies from the true
    surface the cup met there (gt_z_cam, the sim's truth at the poke's time): a frame that no longer shows the pile
    (one a missed poke left, cell/frame_reuse.py, after the pile moved) reads more of these large. Sim only."""
    if poke.gt_depth is None or poke.gt_z_cam is None or poke.g is None:
        return None
    u, v = int(round(poke.g[0])), int(round(poke.g[1]))
    h, w = poke.gt_depth.shape[:2]
    if not (0 <= u < w and 0 <= v < h) or not np.isfinite(poke.gt_depth[v, u]):
        return None
    return abs(float(poke.gt_depth[v, u]) - float(poke.gt_z_cam)) * 1000


def drive(loop, hw, want: int, say: Callable[[str], None], label: str, stop: Callable[[list], bool] | None = None,
          before_attempt: Callable[[int], None] | None = None, max_errors: int = 5, max_swaps: int = 12) -> LoopRun:
    """Attempts of `loop` until it has stored `want` pokes (or `stop(pokes)`), each poke with its cell time
    (`hw.clock()`, simulated in sim) and wall time. A driver error parks the arm and goes on (up to `max_errors`);
    `max_swaps` bin swaps in a row without a poke stop it (an empty-bin check that calls every bin empty)."""
    from drivers.base import DriverError, ProtectiveStop
    pokes: list[dict] = []
    submit = loop.writer.submit

    def keep(record, *a, **k):
        pokes.append(poke_summary(record))
        return submit(record, *a, **k)
    loop.writer.submit = keep
    # The cell time spent going down (the slow descent, or the fast part and the probe), against what a poke
    # spends otherwise (travel, capture, seal wait, carry): what no approach can shorten bounds the speed-up.
    down, descend = [0.0], hw.arm.descend_until_contact

    def timed_descent(*a, **k):
        t = hw.clock()
        try:
            return descend(*a, **k)
        finally:
            down[0] += hw.clock() - t
    hw.arm.descend_until_contact = timed_descent
    # A guided approach in one blended path (Arm.move_path, issue 26): its final straight stretch down is the descent,
    # what the path takes to there travel (planned by drivers.path, as the controller runs it).
    along = hw.arm.move_path

    def timed_path(path, force_threshold=None, during=None):
        from drivers.path import BlendedPath
        t = hw.clock()
        planned = None
        if force_threshold is not None:
            bp = BlendedPath(hw.arm.tcp_pose(), path)
            planned = bp.duration - bp.time_at(bp.s_descent)
        try:
            return along(path, force_threshold, during)
        finally:
            if planned is not None:
                down[0] += min(hw.clock() - t, planned)
    hw.arm.move_path = timed_path
    swap_s, errors, swaps = 0.0, [], 0
    t_start, w_start, last_say = hw.clock(), time.monotonic(), time.monotonic()
    while len(pokes) < want and not (stop and stop(pokes)):
        if before_attempt is not None:
            before_attempt(len(pokes))
        n, t0, w0, d0 = len(pokes), hw.clock(), time.monotonic(), down[0]
        try:
            rec = loop.attempt()
        except DriverError as exc:
            errors.append(f"{type(exc).__name__}: {exc}")
            say(f"{label} driver error ({len(errors)}): {errors[-1]}")
            if len(errors) > max_errors:
                raise
            if isinstance(exc, ProtectiveStop):
                loop.recover()
            loop.park()
            rec = None
        dt, dw = hw.clock() - t0, time.monotonic() - w0
        if len(pokes) > n:  # one record per attempt (a timed-out descent stored before its error counts too)
            pokes[-1].update(cell_s=dt, wall_s=dw, descent_s=down[0] - d0)
        elif rec is None:
            swap_s += dt
        swaps = 0 if len(pokes) > n else swaps + 1
        if swaps >= max_swaps:
            raise RuntimeError(f"{label} {swaps} attempts in a row without a poke: the empty-bin check calls every "
                               f"bin empty (empty_bin.source {loop.cfg.empty_bin.source}, model {loop.model_version})")
        if time.monotonic() - last_say > 30:
            last_say = time.monotonic()
            say(f"{label}   {len(pokes)}/{want} pokes ({time.monotonic() - w_start:.0f} s)")
    loop.close()
    return LoopRun(pokes, swap_s, hw.clock() - t_start, loop.state.guided, loop.state.overshoots, errors)


def run_sim_loop(cfg, data_dir: Path, want: int, predictor=None, version: str | None = None,
                 say: Callable[[str], None] = print, label: str = "", stop=None,
                 setup: Callable[[object], None] | None = None) -> LoopRun:
    """The pick loop on the simulated cell of `cfg`, storing into `data_dir` until it holds `want` records (what is
    there counts), with `predictor` (or none) as the promoted model; `setup(loop)` before its first attempt
    (closed_loop_pairs' record or replay)."""
    from cell.hardware import build_hardware
    from cell.loop import PickLoop
    from store import Store
    hw = build_hardware(cfg)
    if hasattr(predictor, "attach"):
        predictor.attach(hw)
    hw.connect()
    try:
        with Store.open(data_dir, cell_id=cfg.cell.id) as store:
            have = len(store)
            loop = PickLoop(cfg, hw, store)
            loop.use_model(predictor, version)
            loop.simulated_reset()  # as the daemon starts: a fresh simulated world is a fresh bin fill
            loop.park()
            if setup is not None:
                setup(loop)
            return drive(loop, hw, want - have, say, label, stop)
    finally:
        hw.close()


# ------------------------------------------------------------------------------------------ summaries
def guided_count(pokes: list[dict]) -> int:
    return sum(bool((p.get("approach") or {}).get("guided")) for p in pokes)


def _share(n: int, of: int) -> float | None:
    return n / of if of else None


def label_rmse_mm(pokes: list[dict], exclude=("travel_limit", "timeout"), n_boot: int = 1000) -> tuple[float | None, int, list]:
    """RMSE (mm) of the labels' camera depth against the sim's true surface there, over the usable pokes; their
    number; and the 95 % interval (model.stats.bootstrap_rmse: episodes, then pokes), [None, None] under two."""
    from model.stats import bootstrap_rmse
    use = [p for p in pokes if p["gt_z_cam"] is not None and p["reason"] not in exclude]
    if not use:
        return None, 0, [None, None]
    err = np.array([p["z_cam"] - p["gt_z_cam"] for p in use]) * 1000
    iv = bootstrap_rmse(err, np.array([p["episode"] for p in use]), n=n_boot)
    ci = [None, None] if not np.isfinite(iv.lo) else [float(iv.lo), float(iv.hi)]
    return float(iv.value), len(use), ci


def overshot_by_label(p: dict) -> bool:
    """A guided poke whose label (FK at contact) lies at or above its stand-off: the cup met the surface in the
    fast part (the probe starts at the stand-off and only goes down). Independent of the loop's own flag. The
    sim's injected force faults (`early_retract`) are left out: their label is where a false force reading
    stopped the probe, at its very start when the fault comes at once, not a surface."""
    a = p.get("approach") or {}
    return (bool(a.get("guided")) and a.get("standoff_z") is not None and not p.get("early_retract")
            and p["z"] >= a["standoff_z"] - STANDOFF_TOL_M)


def overshot_by_truth(p: dict) -> bool:
    """A guided poke whose true surface under the rim (the sim's ground truth) lies above its stand-off."""
    a = p.get("approach") or {}
    return (bool(a.get("guided")) and a.get("standoff_z") is not None and p.get("gt_contact_z") is not None
            and p["gt_contact_z"] > a["standoff_z"])


def summarise(run: LoopRun) -> dict:
    """Seconds per poke, guidance, overshoots, fallbacks and label quality of one run."""
    pokes = [p for p in run.pokes if "cell_s" in p]
    secs = [p["cell_s"] for p in pokes]
    guided = [p for p in pokes if (p.get("approach") or {}).get("guided")]
    over = [p for p in guided if p["approach"].get("overshoot")]
    by_label = [p for p in guided if overshot_by_label(p)]
    by_truth = [p for p in guided if overshot_by_truth(p)]
    fallbacks = Counter((p.get("approach") or {}).get("fallback") or "none" for p in pokes if not
                        (p.get("approach") or {}).get("guided"))
    rmse, n_label, ci = label_rmse_mm(pokes)
    g_rmse, g_n, g_ci = label_rmse_mm(guided)
    peaks = np.array([p["peak_force"] for p in pokes if p.get("peak_force") is not None], float)
    return {
        "n": len(pokes), "median_s": statistics.median(secs) if secs else None,
        "cell_s_per_poke": secs,  # for the speed-up's bootstrap interval (closed_loop_pairs.ratio_interval)
        "mean_s": float(np.mean(secs)) if secs else None,
        "median_wall_s": statistics.median([p["wall_s"] for p in pokes]) if pokes else None,  # the emulator's figure
        "per_poke_with_swaps_s": (sum(secs) + run.swap_seconds) / len(secs) if secs else None,
        "clock_span_s": run.clock_span, "swap_s": run.swap_seconds,
        "guided": len(guided), "guided_share": _share(len(guided), len(pokes)),
        "median_s_guided_only": statistics.median([p["cell_s"] for p in guided]) if guided else None,
        "median_descent_s": statistics.median([p["descent_s"] for p in pokes]) if pokes else None,
        # The poke's time but its descent: even a descent taking no time leaves this.
        "median_rest_s": statistics.median([p["cell_s"] - p["descent_s"] for p in pokes]) if pokes else None,
        "loop_guided": run.guided, "loop_overshoots": run.overshoots,
        "overshoots": len(over), "overshoots_by_label": len(by_label),
        "overshoots_by_truth": len(by_truth) if any(p.get("gt_contact_z") is not None for p in guided) else None,
        "early_retracts_guided": sum(1 for p in guided if p.get("early_retract")),
        "overshoots_fast": sum(1 for p in over if p["approach"].get("contact_speed", 0) > 0),
        "overshoot_speeds": sorted({p["approach"].get("contact_speed") for p in over}),
        "overshoot_above_standoff_mm_max": max([(p["z"] - p["approach"]["standoff_z"]) * 1000 for p in by_label],
                                               default=None),
        "fallbacks": {k: {"n": v, "share": v / len(pokes)} for k, v in fallbacks.most_common()},
        "sources": dict(Counter((p.get("approach") or {}).get("source") or "none" for p in pokes)),
        "label_rmse_mm": rmse, "label_rmse_ci_mm": ci, "label_n": n_label,
        "label_rmse_guided_mm": g_rmse, "label_rmse_guided_ci_mm": g_ci, "label_guided_n": g_n,
        "success_rate": _share(sum(p["y"] for p in pokes), len(pokes)), "errors": run.errors,
        "frames_reused": sum(1 for p in pokes if p.get("frame_reused")),
        "frame_stale": frame_stale(pokes),
        "peak_force_n": len(peaks),
        "peak_force_quantiles": {q: float(np.quantile(peaks, float(q))) for q in ("0.5", "0.9", "0.99", "1.0")}
        if len(peaks) else None,
    }


def wilson(k: int, n: int, level: float = 0.95) -> tuple[float | None, float | None]:
    if not n:
        return None, None
    from scipy.stats import binomtest
    ci = binomtest(int(k), int(n)).proportion_ci(level, method="wilson")
    return float(ci.low), float(ci.high)


STALE_MM = 5.0  # a frame's truth at g this far from the surface the cup met: the frame did not show it


def frame_stale(pokes: list[dict]) -> dict:
    """Over fresh and reused frames apart: how many pokes' frames read their true depth at g over STALE_MM from the
    surface met (`frame_truth_mm`; edges do so in fresh frames too), of how many, with Wilson 95 % intervals."""
    out = {}
    for kind, reused in (("fresh", False), ("reused", True)):
        mm = [p["frame_truth_mm"] for p in pokes
              if bool(p.get("frame_reused")) == reused and p.get("frame_truth_mm") is not None]
        k = sum(m > STALE_MM for m in mm)
        out[kind] = {"over": k, "n": len(mm), "share": _share(k, len(mm)), "ci": list(wilson(k, len(mm)))}
    return out
