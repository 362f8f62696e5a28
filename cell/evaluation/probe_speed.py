"""How hard a probe hits against how fast it goes (issue 26): the peak contact force, the stop reason, how far past
the first touch the cup went and the label's error, for a grid of probe speeds, on the bin floor, a rigid box and the
sim's consumer items, in the sim (simulated time) and through ur_rtde against the UR emulator at real time.

Each probe is the cell's own descent: SafeArm.descend_until_contact with the gripper (its seal watched, the vacuum
on) at descent.force_threshold, from STANDOFF over the surface (room to reach the fastest grid speed at the descent's
1 m/s^2) down to the loop's travel limit (the bin floor plus the cup's compression); then the loop's seal wait and
its label (cell.labels on the FK tooltip). The truth is the world's: the sim's ground truth (its bellows K_BELLOWS,
then the braking into the surface, sim_robot.peak_force), the emulator's `peak_force` and `press` over its admin
port. The speed the cell may probe at: the fastest grid speed whose largest peak force stays within MARGIN x
safety.max_force on every surface.

Run: python bench/probe_speed.py [--quick] [--backend sim|emulator|both] [--repeats N] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from cell.config import load_config, parse_config
from cell.evaluation import ROOT
from cell.labels import LabelModel
from cell.safety import SafeArm, SafetyLimits
from kinematics import build_robot, pose_from_xyz_rpy

GRID = (0.02, 0.03, 0.05, 0.08, 0.10, 0.15)  # m/s
QUICK_GRID = (0.03, 0.10)
MARGIN = 0.6  # of safety.max_force: the most a probe may peak at
STANDOFF = 0.03  # m over the surface where a probe starts: 1 m/s^2 reaches 0.15 m/s in 11 mm
BOX = {"name": "box", "center": [0.45, -0.2], "size": [0.10, 0.10, 0.05], "leak": 1.0}  # rigid, never seals
FLOOR_XY = (0.36, -0.30)  # a point of the pick bin's floor clear of BOX (and of the walls by the cup and 3 cm)
ITEMS = ROOT / "config" / "items" / "consumer.yaml"


@dataclass
class Probe:
    backend: str
    surface: str  # floor | box | an item's name
    speed: float
    reason: str
    peak_force: float  # N, the truth's
    past_touch: float  # m the cup went past the first touch (its press at rest)
    label_error: float  # m, the label's z minus the true surface's
    y: int
    stopped_by: str | None = None  # the UR driver's: controller | host


def surface_kind(item: str | None) -> str:
    """floor (or a wall), box (the emulator's BOX, the sim's box_0) or the item's name."""
    return "floor" if item is None else ("box" if item.rsplit("_", 1)[0] == BOX["name"] else item)


class Prober:
    """The cell's probe on one connected arm and gripper of `cfg`."""

    def __init__(self, cfg, arm, gripper):
        self.cfg, self.gripper = cfg, gripper
        self.robot = build_robot(cfg.robot)
        self.arm = SafeArm(arm, SafetyLimits(cfg), self.robot)
        self.labels = LabelModel.from_config(cfg)

    def over(self, x: float, y: float, z: float) -> None:
        """Tool down at (x, y, z); to another (x, y) by way of the travel height, as the loop goes (no wall between)."""
        s = self.cfg.safety
        v, acc = min(0.5, s.max_speed), min(1.0, s.max_acceleration)
        here = self.arm.tcp_pose()[:3, 3]
        if np.hypot(x - here[0], y - here[1]) > 1e-3:
            t = self.arm.limits.travel_z
            for p in ([here[0], here[1], t], [x, y, t]):
                self.arm.move_to(pose_from_xyz_rpy(p, [np.pi, 0.0, 0.0]), v, acc)
        self.arm.move_to(pose_from_xyz_rpy([x, y, z], [np.pi, 0.0, 0.0]), v, acc)

    def probe(self, x: float, y: float, top: float, floor: float, speed: float):
        """Descend at `speed` from STANDOFF over `top` at (x, y): (contact result, y, label z). Leaves the cup at
        the stand-off again, the vacuum off."""
        c, g = self.cfg, self.gripper
        self.over(x, y, top + STANDOFF)
        g.vacuum_on()
        try:
            travel = top + STANDOFF - floor + c.gripper.compression  # the loop's: down to just under the floor
            res = self.arm.descend_until_contact(speed, travel, c.descent.force_threshold, g)
            success = bool(g.wait_seal(c.gripper.seal_wait_s))
            label = self.labels.point(self.robot.tooltip_position(res.q), self.robot.fk(res.q)[:3, 2], res.reason, res.force)
        finally:
            g.vacuum_off()
        return res, int(success), float(label[2])

    def lift(self, x: float, y: float, top: float) -> None:
        self.over(x, y, top + STANDOFF)


# ------------------------------------------------------------------------------------------------- the sim
def bench_config(path: Path, data_dir: Path, grid, **edits) -> dict:
    """`path`'s config with its data in `data_dir`, safety.max_descent_speed raised to the grid's fastest (the bench
    measures beyond today's limit; nothing else changes), and `edits` as {section: {field: value}}."""
    d = yaml.safe_load(path.read_text())
    d["cell"]["data_dir"] = str(data_dir)
    d.setdefault("retrain", {})["enabled"] = False
    d["safety"]["max_descent_speed"] = max(max(grid), d["safety"]["max_descent_speed"])
    for section, fields in edits.items():
        d.setdefault(section, {}).update(fields)
    return d


def sim_probes(grid, repeats: int, tmp: Path, seed: int = 0, log=print, worlds=("box", "consumer")) -> list[Probe]:
    """In the sim (config/sim.yaml, guided approach off, no faulty force readings): the floor and a rigid box (a box
    world of one item that never seals), then the consumer pile at its items' tops."""
    from cell.hardware import build_hardware
    (tmp / "box.yaml").write_text(yaml.safe_dump({"items": [{"name": BOX["name"], "shape": "box", "size": BOX["size"],
                                                             "mass": 0.5, "colours": [[0.4, 0.4, 0.4]],
                                                             "suction": {"seal_prob": 0.0}}]}))
    out: list[Probe] = []
    for world, items in ((w, tmp / "box.yaml" if w == "box" else ITEMS) for w in worlds):
        d = bench_config(ROOT / "config" / "sim.yaml", tmp / f"data-{world}", grid,
                         sim={"items": [str(items)], "n_items": [1, 1] if world == "box" else [10, 16], "seed": seed,
                              "early_retract_fraction": 0.0})
        d["descent"]["approach"]["guided"] = False
        cfg = parse_config(d)
        hw = build_hardware(cfg, check_view=False)
        hw.connect()
        try:
            p = Prober(cfg, hw.arm, hw.gripper)
            w = hw.arm.world
            lo = min(b.T[2, 3] for b in w.bins.values())
            for speed in grid:
                for r in range(repeats):
                    for x, y in sim_targets(w, world, r):
                        top = sim_top(w, x, y, hw.arm)
                        res, ok, z = p.probe(x, y, top, lo, speed)
                        gt = res.ground_truth
                        out.append(Probe("sim", surface_kind(gt.get("item")), speed, res.reason.value, float(gt["peak_force"]),
                                         float(gt.get("press", 0.0)), z - float(gt.get("contact_z", top)), ok))
                        p.lift(x, y, top)
                log(f"  sim {world}: {speed:.2f} m/s done")
        finally:
            hw.close()
    return out


def sim_targets(world, kind: str, r: int):
    """Where a sim probe goes: the box's centre and a floor point beside it; or each item's centre in the pick bin."""
    if kind == "box":
        c = world.item_position(0)[:2]
        pick = world.bins["A"].T[:2, 3]
        away = pick + 0.09 * np.sign(pick - c + 1e-9)  # the bin's far corner from the box
        return [(float(c[0]), float(c[1])), (float(away[0]), float(away[1]))]
    return [tuple(map(float, world.item_position(it.index)[:2])) for it in world.items_in_bin("A")][r % 3::3]


def sim_top(world, x: float, y: float, arm) -> float:
    """The highest true surface under the cup's footprint at (x, y)."""
    from sim_drivers.world import SCENE
    z, _, _ = world.cast_down(np.array([x, y]) + arm.disc, 1.0, SCENE, -1)
    return float(np.nanmax(np.where(np.isfinite(z), z, -np.inf)))


# --------------------------------------------------------------------------------------------- the emulator
def emulator_probes(grid, repeats: int, tmp: Path, bins: bool = True, log=print, edits: dict | None = None) -> list[Probe]:
    """Through ur_rtde against the UR emulator at real time (config/sim_ur.yaml): the floor and a rigid box in its flat
    world; with `bins`, then its MuJoCo bin world of consumer items at points across the pick bin."""
    from drivers.ur import build_ur
    from sim_drivers.ur_emulator.testing import EmulatorProcess
    out: list[Probe] = []
    path = tmp / "sim_ur.yaml"
    d = bench_config(ROOT / "config" / "sim_ur.yaml", tmp / "data-ur", grid, **(edits or {}))
    d["sim"]["items"] = [str(ITEMS)]
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    cfg = load_config(path)
    for world in ("flat", "bins") if bins else ("flat",):
        with EmulatorProcess(path, time_scale=1.0, world=world, log=tmp / f"emulator-{world}.log") as em:
            arm, gripper = build_ur(cfg.arm, cfg.gripper, cfg.robot.tool_offset)
            arm.connect()
            gripper.connect()
            try:
                p = Prober(cfg, arm, gripper)
                rng = np.random.default_rng(0)
                for speed in grid:
                    for _ in range(repeats):
                        for x, y, spec in emulator_targets(world, rng):
                            out.append(emulator_probe(em, p, arm, x, y, spec, speed))
                    log(f"  emulator {world}: {speed:.2f} m/s done")
            finally:
                gripper.close()
                arm.close()
    return out


def emulator_targets(world: str, rng):
    if world == "flat":
        return [(*BOX["center"], {"floor_z": 0.0, "boxes": [BOX]}), (*FLOOR_XY, {"floor_z": 0.0, "boxes": [BOX]})]
    xy = np.array([0.45, -0.2]) + rng.uniform(-1, 1, (2, 2)) * [0.15 - 0.05, 0.17 - 0.05]  # the pick bin, 5 cm in
    return [(float(x), float(y), None) for x, y in xy]


def emulator_probe(em, p: Prober, arm, x: float, y: float, spec, speed: float) -> Probe:
    p.over(x, y, p.arm.limits.travel_z)
    # peak_force back to 0, the arm where it is (and a fresh flat world); then the true surface under the cup
    em.admin("reset", q=arm.joint_positions().tolist(), **({"world": spec} if spec is not None else {}))
    time.sleep(0.02)
    st = em.admin("status")
    top, item = float(st["surface_z"]), st["surface_item"]
    res, ok, z = p.probe(x, y, top, 0.0, speed)
    st = em.admin("status")  # the arm stands: the press it rests at, the highest force since the reset
    probe = Probe("emulator", surface_kind(item), speed, res.reason.value, float(st["peak_force"]), float(st["press"]),
                  z - top, ok, arm.stopped_by)
    p.lift(x, y, top)
    return probe


# ------------------------------------------------------------------------------------------------ the table
def summarise(probes: list[Probe], max_force: float) -> dict:
    """Per backend, surface class (floor, box, items) and speed: n, the stop reasons, median and max of each figure."""
    rows = []
    key = sorted({(p.backend, "items" if p.surface not in ("floor", "box") else p.surface, p.speed) for p in probes})
    for backend, surface, speed in key:
        ps = [p for p in probes if p.backend == backend and p.speed == speed
              and ("items" if p.surface not in ("floor", "box") else p.surface) == surface]
        f = np.array([p.peak_force for p in ps])
        past = np.array([p.past_touch for p in ps])
        err = np.array([p.label_error for p in ps])
        reasons = {r: sum(p.reason == r for p in ps) for r in sorted({p.reason for p in ps})}
        rows.append({"backend": backend, "surface": surface, "speed": speed, "n": len(ps), "reasons": reasons,
                     "seals": sum(p.y for p in ps), "by_controller": sum(p.stopped_by == "controller" for p in ps),
                     "peak_force_median": float(np.median(f)), "peak_force_max": float(f.max()),
                     "past_touch_median": float(np.median(past)), "past_touch_max": float(past.max()),
                     "label_error_median": float(np.median(err)), "label_error_max_abs": float(np.abs(err).max())})
    return {"max_force": max_force, "margin": MARGIN, "rows": rows, "chosen": choose(rows, max_force)}


def choose(rows: list[dict], max_force: float) -> dict:
    """Per backend and over all of them: the fastest speed whose max peak force is within MARGIN x max_force on
    every surface, and every slower speed too (a speed that passes only between failures is not a margin)."""
    out = {}
    for backend in sorted({r["backend"] for r in rows}) + ["all"]:
        rs = [r for r in rows if backend in ("all", r["backend"])]
        ok = None
        for speed in sorted({r["speed"] for r in rs}):
            if all(r["peak_force_max"] <= MARGIN * max_force for r in rs if r["speed"] == speed):
                ok = speed
            else:
                break
        out[backend] = ok
    return out


def table(summary: dict) -> str:
    lim = summary["margin"] * summary["max_force"]
    lines = [f"peak contact force against probe speed (limit {summary['margin']:.0%} of safety.max_force = {lim:.0f} N)",
             f"{'backend':9} {'surface':7} {'m/s':>5} {'n':>3}  {'peak N med/max':>15}  {'past touch mm med/max':>21}  "
             f"{'label err mm med/|max|':>22}  stops"]
    for r in summary["rows"]:
        flag = "" if r["peak_force_max"] <= lim else "  OVER"
        lines.append(f"{r['backend']:9} {r['surface']:7} {r['speed']:5.2f} {r['n']:3d}  "
                     f"{r['peak_force_median']:6.1f} / {r['peak_force_max']:5.1f}  "
                     f"{r['past_touch_median'] * 1e3:9.2f} / {r['past_touch_max'] * 1e3:5.2f}  "
                     f"{r['label_error_median'] * 1e3:+10.2f} / {r['label_error_max_abs'] * 1e3:5.2f}  "
                     f"{' '.join(f'{k} {v}' for k, v in r['reasons'].items())}, y=1 {r['seals']}"
                     + (f", by the controller {r['by_controller']}" if r["backend"] == "emulator" else "") + flag)
    lines.append("fastest grid speed within the limit on every surface: "
                 + ", ".join(f"{k} {v if v is not None else 'none'}" for k, v in summary["chosen"].items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", choices=("sim", "emulator", "both"), default="both")
    ap.add_argument("--speeds", type=float, nargs="+", default=None, help=f"m/s (default {' '.join(map(str, GRID))})")
    ap.add_argument("--repeats", type=int, default=5, help="probes per surface and speed (default 5)")
    ap.add_argument("--no-items", action="store_true", help="emulator: the flat world only (floor and box)")
    ap.add_argument("--quick", action="store_true", help=f"a short check: speeds {QUICK_GRID}, 1 repeat, no emulator items")
    ap.add_argument("--json", type=Path, default=None, help="write the probes and the table here")
    a = ap.parse_args(argv)
    grid = tuple(sorted(a.speeds or (QUICK_GRID if a.quick else GRID)))
    if min(grid) <= 0 or max(grid) > 0.5 or a.repeats < 1:  # 0.5: safety.max_descent_speed's own bound
        ap.error("--speeds must lie in (0, 0.5] m/s and --repeats be at least 1")
    if a.json is not None and not a.json.parent.is_dir():  # before minutes of probing, not after
        ap.error(f"--json {a.json}: no folder {a.json.parent}")
    repeats = 1 if a.quick else a.repeats
    max_force = load_config(ROOT / "config" / "ur5e_realsense.yaml").safety.max_force
    probes: list[Probe] = []
    with tempfile.TemporaryDirectory(prefix="probe-speed-") as t:
        if a.backend in ("sim", "both"):
            probes += sim_probes(grid, repeats, Path(t))
        if a.backend in ("emulator", "both"):
            probes += emulator_probes(grid, repeats, Path(t), bins=not (a.quick or a.no_items))
    summary = summarise(probes, max_force)
    print(table(summary))
    if a.json is not None:
        a.json.write_text(json.dumps({**summary, "grid": grid, "repeats": repeats,
                                      "probes": [asdict(p) for p in probes]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
