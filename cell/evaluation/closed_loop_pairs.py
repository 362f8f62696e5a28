"""The approach's own speed-up, apart from what the policy chooses (issue 26): the slow run's decisions replayed with
the guided approach on an identically seeded simulated cell, and the two runs compared poke by poke.

A run's decisions are, per attempt, the empty-bin check's verdict and, where it poked, the grasp the policy chose
(pixel, base-frame target). `record` keeps them on a `Tape`; `replay` makes a second loop take exactly those
decisions in the same order (its own policy and empty-bin check are not asked), so both runs swap bins at the same
attempts and poke the same targets: only the motion differs. The worlds still drift apart where the motions leave
the pile differently (a seal one way, a miss the other); `paired_speedup` says how many pairs ended the same way.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from cell.policy import Grasp


class ReplayMismatch(RuntimeError):
    """The replaying loop asked for a decision the tape does not hold next (its run went another way)."""


class Tape:
    """Decisions in the order a loop took them: {"empty": bool} per empty-bin check, {"grasp": {...}} per chosen
    grasp (pixel, target, from_sensor, policy and the pick bin it was chosen in)."""

    def __init__(self, events: list[dict] | None = None):
        self.events: list[dict] = list(events or [])
        self.pos = 0  # the next event `take` hands out

    def take(self, kind: str) -> Any:
        if self.pos >= len(self.events):
            raise ReplayMismatch(f"the tape's {len(self.events)} decisions are used up; the loop asked for a {kind}")
        event = self.events[self.pos]
        if kind not in event:
            raise ReplayMismatch(f"decision {self.pos} on the tape is {sorted(event)}, the loop asked for a {kind}")
        self.pos += 1
        return event[kind]

    def grasps(self) -> list[dict]:
        return [e["grasp"] for e in self.events if "grasp" in e]

    def save(self, path: Path, **more: Any) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"events": self.events, **more}))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> tuple[Tape, dict]:
        """The tape and whatever else was saved beside it (the recorded run's pokes)."""
        d = json.loads(path.read_text())
        return cls(d.pop("events")), d


def _grasp_dict(g: Grasp, pick_bin: str) -> dict:
    return {"pixel": [float(g.pixel[0]), float(g.pixel[1])], "target": [float(x) for x in g.target],
            "from_sensor": bool(g.from_sensor), "policy": g.policy, "bin": pick_bin}


def record(loop, tape: Tape) -> None:
    """From now on every empty-bin verdict and grasp of `loop` (a cell.loop.PickLoop) goes onto `tape` too."""
    check, choose = loop.check_empty, loop.policy.choose

    def checked(frame):
        empty = bool(check(frame))
        tape.events.append({"empty": empty})
        return empty

    def chosen(*a, **k):
        g = choose(*a, **k)
        tape.events.append({"grasp": _grasp_dict(g, loop.state.pick_bin)})
        return g
    loop.check_empty, loop.policy.choose = checked, chosen


class ReplayPolicy:
    """The tape's grasps, in order, whatever the frame shows; a grasp chosen in the other bin is a mismatch."""

    def __init__(self, loop, tape: Tape):
        self.loop, self.tape = loop, tape
        self.name = "replay"

    def choose(self, frame, bin_box, T_base_cam, prediction=None) -> Grasp:
        g = self.tape.take("grasp")
        if g["bin"] != self.loop.state.pick_bin:
            raise ReplayMismatch(f"decision {self.tape.pos - 1}: the recorded grasp is in bin {g['bin']}, the "
                                 f"replaying loop picks from bin {self.loop.state.pick_bin}")
        return Grasp((g["pixel"][0], g["pixel"][1]), np.asarray(g["target"], float), g["from_sensor"], g["policy"])


def replay(loop, tape: Tape) -> None:
    """`loop` takes the tape's decisions instead of its own policy's and empty-bin check's."""
    tape.pos = 0
    loop.check_empty = lambda frame: bool(tape.take("empty"))
    loop.policy = ReplayPolicy(loop, tape)


# ---------------------------------------------------------------------------------------- the comparison
def _key(p: dict, seen: Counter) -> tuple:
    k = tuple(p["cmd"])
    seen[k] += 1
    return (*k, seen[k])  # a pixel chosen twice (the uncertainty policy's pixel centres) pairs in order


def pairs(a: list[dict], b: list[dict]) -> list[tuple[dict, dict]]:
    """The pokes of runs `a` and `b` (closed_loop_runs.poke_summary's, with cell_s) at the same commanded pixel,
    in `a`'s order: a poke only one run made (a driver error in the other) has no pair."""
    seen_b: Counter = Counter()
    by_key = {_key(p, seen_b): p for p in b if "cell_s" in p and p.get("cmd")}
    seen_a: Counter = Counter()
    return [(p, by_key[k]) for p in a if "cell_s" in p and p.get("cmd") and (k := _key(p, seen_a)) in by_key]


def _median_ratio(x, y, axis=-1):
    return np.median(x, axis=axis) / np.median(y, axis=axis)


def ratio_interval(x, y, *, paired: bool, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> list:
    """A percentile bootstrap interval (scipy.stats.bootstrap) of median(x) / median(y): resampling pairs when
    `paired`, else each sample on its own. [None, None] under two values a side."""
    if min(len(x), len(y)) < 2:
        return [None, None]
    from scipy.stats import bootstrap
    r = bootstrap((np.asarray(x, float), np.asarray(y, float)), _median_ratio, paired=paired, vectorized=True,
                  n_resamples=n_boot, confidence_level=level, method="percentile", rng=np.random.default_rng(seed))
    lo, hi = r.confidence_interval
    return [float(lo), float(hi)] if np.isfinite(lo) and np.isfinite(hi) else [None, None]


def same_outcome(a: dict, b: dict, tol_m: float = 0.005) -> bool:
    """Both pokes of a pair ended alike (seal or not, stop reason) with labels within `tol_m`: the worlds still
    agreed there."""
    return a["y"] == b["y"] and a["reason"] == b["reason"] and abs(a["z"] - b["z"]) <= tol_m


def paired_speedup(slow: list[dict], guided: list[dict], n_boot: int = 2000, seed: int = 0) -> dict:
    """The slow run's pokes against the guided replay's at the same points: medians of cell s/poke, their ratio
    with a paired bootstrap interval, n pairs, and how many pairs ended alike (and their ratio)."""
    ps = pairs(slow, guided)
    s, g = [a["cell_s"] for a, _ in ps], [b["cell_s"] for _, b in ps]
    alike = [(a, b) for a, b in ps if same_outcome(a, b)]
    sa, ga = [a["cell_s"] for a, _ in alike], [b["cell_s"] for _, b in alike]
    med = lambda v: float(np.median(v)) if v else None  # noqa: E731
    return {
        "n": len(ps), "unpaired": len(slow) + len(guided) - 2 * len(ps),
        "median_slow_s": med(s), "median_guided_s": med(g),
        "speedup": med(s) / med(g) if ps and med(g) else None,
        "speedup_ci": ratio_interval(s, g, paired=True, n_boot=n_boot, seed=seed),
        "median_descent_slow_s": med([a["descent_s"] for a, _ in ps]),
        "median_descent_guided_s": med([b["descent_s"] for _, b in ps]),
        "guided": sum(bool((b.get("approach") or {}).get("guided")) for _, b in ps),
        "same_outcome": len(alike),
        "speedup_same_outcome": med(sa) / med(ga) if alike and med(ga) else None,
        "speedup_same_outcome_ci": ratio_interval(sa, ga, paired=True, n_boot=n_boot, seed=seed),
    }
