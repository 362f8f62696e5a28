"""`cell teach bins`: where the bins really are (centre, yaw, inner size), written into bins.*.pose/size.

The configured bins are where the search starts and say which side is which: set them roughly first
(from the drawing, within a few cm), then teach. Two methods:

- `freedrive` (a real UR arm: ur_rtde teachMode): the arm goes slack and a person guides the cup into each
  corner of each bin in turn (the cup on the floor, its rim against both walls, pressed down until the cup
  is squeezed, as a poke's force stop squeezes it), then onto the rim, pressing Enter at each; the TCP is
  read there. The corners are the cup-centre rectangle inset by the cup's radius from the walls.
- `poke` (any arm, the simulated one too): the bins must be empty, and set a few cm *larger* than they
  are (below the rims the cup may only go inside a configured bin). Along two lines across each wall the
  cup touches the floor near the wall and the wall's top further out, and halves the gap between them
  until the rim's edge is found to `--tolerance`: there the cup's rim meets the wall's inner face, a cup's
  radius from the cup's centre. The floor's and the rim's heights come from the same touches.

Either way a least-squares rectangle over the points gives the centre, the yaw (about z, near the
configured one) and the inner size; the floor's height is the pose's z and the rim's the size's third
number. The touches see heights through robot.tool_offset, so calibrate the tool first (`cell calibrate tcp`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cell.config import load_config, write_config
from cell.errors import UserError

BIN_KEYS = {"pick": "A", "place": "B"}
SEARCH = 0.04  # m: how far inside the configured wall the poke method looks for the real one
TOLERANCE = 0.0002  # m: the poke method's bisection stops when the rim's edge is bracketed this closely
LINES_AT = 0.5  # the poke method's two lines across each wall, at +-this fraction of the wall's half length
MAX_FIT_RMS = 0.003  # m: taught points further off a rectangle than this are refused (a corner taught wrong)
STILL_RAD, STILL_DT, STILL_READS = 2e-4, 0.02, 3  # freedrive: joints this close, 3 reads 20 ms apart: at rest
STILL_TIMEOUT = 3.0  # s after Enter for the arm to come to rest before the person is asked again
FLOOR_SPREAD = 0.005  # m: a floor touch further than this from the others' median did not stop on the floor
MAX_OFF_FLOOR = 0.25  # of the floor touches may stop off it (faulty force readings) before the bin counts as not empty


@dataclass
class TaughtBin:
    name: str
    centre: np.ndarray  # (x, y) m
    yaw: float  # rad
    size: np.ndarray  # inner x, y, z (m)
    floor_z: float
    rms: float  # m, the rectangle fit's residual

    def updates(self) -> dict:
        return {f"bins.{self.name}.pose": {"xyz": [*map(float, self.centre), float(self.floor_z)],
                                           "rpy": [0.0, 0.0, float(self.yaw)]},
                f"bins.{self.name}.size": [float(v) for v in self.size]}


def register(sub) -> None:
    p = sub.add_parser("teach", help="teach where the bins are (freedrive or touches), written into the config")
    t = p.add_subparsers(dest="teach_command", metavar="WHAT", required=True)
    b = t.add_parser("bins", help="find each bin's pose (centre, yaw) and size; write bins.*.pose and bins.*.size",
                     description=__doc__.split("\n\n")[0])
    b.add_argument("--config", default="config/sim.yaml")
    b.add_argument("--method", choices=("freedrive", "poke"), default=None,
                   help="freedrive (guide the arm by hand; real UR arms) or poke (touch along the walls; empty bins). "
                        "Default: poke for a simulated arm, freedrive otherwise")
    b.add_argument("--bins", default="pick,place", help="which bins, comma-separated (default pick,place)")
    b.add_argument("--search", type=float, default=SEARCH, metavar="M",
                   help=f"poke: how far inside each configured wall to look for the real one (default {SEARCH} m)")
    b.add_argument("--tolerance", type=float, default=TOLERANCE, metavar="M",
                   help=f"poke: how closely to find each wall (default {TOLERANCE} m)")
    b.add_argument("--yes", action="store_true", help="write the result into the config without asking")
    b.set_defaults(func=_teach_bins)


# ------------------------------------------------------------------------------------- freedrive
def teach_freedrive(s, names: list[str], ask=None) -> list[TaughtBin]:
    """A person guides the slack arm to each bin's corners (in the order the configured bin lists them) and
    rim; `ask(prompt)` waits for their Enter (input() by default)."""
    from cell.bringup.session import fit_rectangle, fmt

    ask = ask or input

    arm = s.hw.arm
    if not hasattr(arm, "teach_mode"):
        raise UserError(f"arm.kind {s.cfg.arm.kind}: this arm has no freedrive; use --method poke")
    r = s.limits.cup_radius
    print("freedrive: the arm goes slack now; guide it by hand (the safety limits do not hold it back)")
    arm.teach_mode()
    taught = []
    try:
        for name in names:
            box = s.limits.bins[BIN_KEYS[name]]
            tips = []
            for i, c in enumerate(box.corners_xy()):
                tips.append(_held_tcp(s, ask, f"bins.{name}, corner {i + 1} of 4 (the one near {fmt(c, 3)}): cup on the floor "
                                               "in the corner, its rim against both walls, pressed until the cup is squeezed; "
                                               "then press Enter ")[:3, 3])
                print(f"  corner {i + 1}: tooltip {fmt(tips[-1])} m")
            rim = float(_held_tcp(s, ask, f"bins.{name}, rim: cup on the top of a wall, pressed until squeezed; then press "
                                          "Enter ")[2, 3])
            print(f"  rim: tooltip z {rim:.4f} m")
            tips = np.array(tips)
            signs = [(-1, -1), (1, -1), (1, 1), (-1, 1)]  # Box.corners_xy's order
            sides = [side for sx, sy in signs for side in ((0, sx), (1, sy))]
            fit = fit_rectangle(np.repeat(tips[:, :2], 2, axis=0), sides, box)
            floor = float(np.mean(tips[:, 2]))
            taught.append(_checked(name, fit, r, floor, rim, "the corners"))
    finally:
        arm.end_teach_mode()
    print("freedrive ended: the arm holds its position again")
    return taught


def _held_tcp(s, ask, prompt: str) -> np.ndarray:
    """The TCP where the person holds the arm when they press Enter, once the joints have stood still for a
    moment (asked again while the arm keeps moving; the state stream may also be a package behind)."""
    while True:
        try:
            ask(prompt)
        except EOFError:
            raise UserError("teach bins: the input ended before every point was taught; nothing written") from None
        deadline = time.monotonic() + STILL_TIMEOUT
        q, still = s.arm.joint_positions(), 1
        while still < STILL_READS and time.monotonic() < deadline:
            time.sleep(STILL_DT)
            q2 = s.arm.joint_positions()
            still = still + 1 if np.max(np.abs(q2 - q)) < STILL_RAD else 1
            q = q2
        if still >= STILL_READS:
            return s.tcp()
        prompt = "the arm is still moving: hold it still where it should be, then press Enter "


# ------------------------------------------------------------------------------------------ poke
def teach_poke(s, names: list[str], search: float, tolerance: float) -> list[TaughtBin]:
    """Finds each wall of each bin by touches (see the module's docstring)."""
    from cell.bringup.session import fit_rectangle

    s.start()
    taught = []
    for name in names:
        box = s.limits.bins[BIN_KEYS[name]]
        floor_cfg, rim_cfg = float(box.lo[2]), float(box.hi[2])
        finder = _WallFinder(s, name, box, (floor_cfg + rim_cfg) / 2, search, tolerance)
        points, sides = [], []
        for axis in (0, 1):
            for sign in (-1, 1):
                for along in (-LINES_AT, LINES_AT):
                    points.append(finder.find(axis, sign, along * box.half_xy[1 - axis]))
                    sides.append((axis, sign))
        floors, rims = np.array(finder.floors), np.array(finder.rims)
        # A faulty force reading stops a touch early now and then; many touches off the floor mean something is there.
        off = np.abs(floors - np.median(floors)) > FLOOR_SPREAD
        if off.mean() > MAX_OFF_FLOOR:
            raise UserError(f"bins.{name}: {off.sum()} of {len(floors)} floor touches are more than {FLOOR_SPREAD * 1000:.0f} mm "
                            f"off the others (z {floors.min():.4f} to {floors.max():.4f} m): something lies in the bin; empty "
                            "it and teach again. Nothing written")
        fit = fit_rectangle(np.array(points), sides, box)
        taught.append(_checked(name, fit, s.limits.cup_radius, float(np.median(floors)), float(np.median(rims)),
                               "the walls found"))
        print(f"  bins.{name}: {finder.touches} touches")
    s.start()  # home again
    return taught


class _WallFinder:
    """Bisects, along a line across one wall, between a touch that reached the floor and one that stopped on
    the wall's top, for where the cup's rim starts to land on the wall."""

    def __init__(self, s, name: str, box, rim_above: float, search: float, tolerance: float):
        self.s, self.name, self.box, self.rim_above = s, name, box, rim_above
        self.search, self.tol = search, tolerance
        self.floors: list[float] = []
        self.rims: list[float] = []
        self.touches = 0

    def _on_rim(self, axis: int, sign: int, u: float, along: float) -> bool:
        from cell.bringup.session import stopped_on_surface

        local = np.zeros(2)
        local[axis], local[1 - axis] = sign * u, along
        x, y = self.box.from_local_xy(local)[0]
        r = self.s.touch(float(x), float(y))
        self.touches += 1
        z = float(self.s.contact(r)[2])
        if not stopped_on_surface(r):
            raise UserError(f"bins.{self.name}: the touch at ({x:.4f}, {y:.4f}) m found nothing down to z {z:.4f} m: "
                            f"is the bin's floor lower than bins.{self.name}.pose says?")
        on_rim = z > self.rim_above
        (self.rims if on_rim else self.floors).append(z)
        return on_rim

    def find(self, axis: int, sign: int, along: float) -> np.ndarray:
        """The cup's centre (x, y) in base where its rim meets this wall's top."""
        wall = f"bins.{self.name}'s {'-+'[sign > 0]}{'xy'[axis]} wall"
        outer = float(self.box.half_xy[axis] - self.s.limits.cup_radius) - 1e-4  # the furthest a cup may go down
        inner = max(outer - self.search, 0.0)
        if self._on_rim(axis, sign, inner, along):
            raise UserError(f"{wall}: already on the rim {self.search * 1000:.0f} mm inside the configured wall: the bin is "
                            f"not where bins.{self.name} says (or --search is too short). Nothing written")
        if not self._on_rim(axis, sign, outer, along):
            raise UserError(f"{wall}: the floor still, a cup's radius inside the configured wall: the real wall is beyond "
                            f"it; make bins.{self.name}.size a few cm larger than the bin and teach again. Nothing written")
        lo, hi = inner, outer
        while hi - lo > self.tol:
            mid = (lo + hi) / 2
            if self._on_rim(axis, sign, mid, along):
                hi = mid
            else:
                lo = mid
        local = np.zeros(2)
        local[axis], local[1 - axis] = sign * (lo + hi) / 2, along
        return self.box.from_local_xy(local)[0]


# ----------------------------------------------------------------------------------- the result
def _checked(name: str, fit, inset: float, floor: float, rim: float, what: str) -> TaughtBin:
    if fit.rms > MAX_FIT_RMS:
        raise UserError(f"bins.{name}: {what} are {fit.rms * 1000:.1f} mm (rms) off the best rectangle: taught out of order "
                        "or not against the walls? Nothing written")
    if rim <= floor:
        raise UserError(f"bins.{name}: the rim (z {rim:.4f} m) is not above the floor (z {floor:.4f} m). Nothing written")
    size = np.r_[2 * (fit.half + inset), rim - floor]
    return TaughtBin(name, fit.centre, fit.yaw, size, floor, fit.rms)


def _teach_bins(args) -> int:
    from cell.bringup.session import fmt, open_session

    cfg = load_config(args.config)
    names = [n.strip() for n in args.bins.split(",") if n.strip()]
    bad = [n for n in names if n not in BIN_KEYS]
    if bad or not names:
        raise UserError(f"--bins: {','.join(bad) or args.bins!r}: name pick and/or place", status=2)
    method = args.method or ("poke" if cfg.arm.kind in ("sim", "instant") else "freedrive")
    with open_session(cfg, "teach bins") as s:
        if method == "freedrive":
            taught = teach_freedrive(s, names)
        else:
            print(f"poking along the walls of bins {', '.join(names)} (empty, configured a few cm larger than they are)")
            taught = teach_poke(s, names, args.search, args.tolerance)
    updates = {}
    for t in taught:
        b = getattr(cfg.bins, t.name)
        print(f"bins.{t.name}: centre {fmt(t.centre)} m, yaw {np.degrees(t.yaw):+.3f} deg, floor z {t.floor_z:.4f} m, "
              f"size {fmt(t.size)} m (fit rms {t.rms * 1000:.2f} mm); configured: {fmt(b.pose.xyz)} m, yaw "
              f"{np.degrees(b.pose.rpy[2]):+.3f} deg, size {fmt(b.size)} m")
        updates.update(t.updates())
    if write_config(args.config, updates, yes=args.yes):
        from cell.preflight import check_config
        from kinematics import build_robot

        new = load_config(args.config)
        for problem in check_config(new, build_robot(new.robot)):
            print(f"note: `cell check-config` will refuse this until fixed: {problem}")
    return 0
