"""The depth-guided approach (issue 15): with a prediction to trust, the cup goes fast (a guarded descent at
descent.approach.speed) to a stand-off k * sigma + margin over the predicted contact and probes from there; a
contact during the fast part is an overshoot, counted, logged and stored; where the prediction is not to be
trusted the slow descent from travel height runs as before, and every record says which it was and why.

The predictor is an oracle built from the simulated frame's ground truth: per pixel the depth where the cup
stops (the highest true surface within the cup's radius in the base frame plus the cup's compression, what the
labels are), with a bias and a sigma of the test's choosing, so that the control logic is driven deterministically."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cell.config import load_config, set_dotted
from cell.hardware import Hardware
from cell.loop import PickLoop
from cell.policy import Grasp, deproject_pixels
from cell.preflight import check_config
from cell.safety import SafeArm, SafetyLimits
from conftest import emulator_fixtures, sim_dict, sim_ur_dict, write_config
from drivers.base import Arm, ContactResult, ProtectiveStop, SafetyViolation, StopReason
from kinematics import build_robot
from sim_drivers.build import build_sim_cell
from store import Store


class Tap:
    """Keeps the frame `camera` gave last (the loop predicts for the frame it read last: captured at the clear
    pose, or ahead during a carry)."""

    def __init__(self, camera):
        self.frame, read = None, camera.read

        def reading(*args, **kwargs):
            self.frame = read(*args, **kwargs)
            return self.frame
        camera.read = reading


class Oracle:
    """A model that knows the truth: z-hat = where the cup stops (the highest true surface within the cup's radius in
    the base frame, where the cup really moves, plus its compression: what the labels are) + `bias`, sigma `sigma`
    everywhere, for the frame `tap` saw last."""

    def __init__(self, cfg, tap: Tap | None = None, bias: float = 0.0, sigma: float = 0.003):
        self.cfg, self.tap, self.bias, self.sigma = cfg, tap, bias, sigma

    def footprint(self, frame, op=cv2.erode) -> np.ndarray:
        """`op` (erode: the minimum, dilate: the maximum) of the true depth over the cup's image disc at each pixel:
        a disc of the cup's radius at that pixel's depth, rounded up to whole pixels."""
        gt = frame.ground_truth["depth"].astype(np.float32)
        r_px = np.ceil(self.cfg.gripper.cup_diameter / 2 * frame.intrinsics.fx / gt).astype(int)
        out = np.empty_like(gt)
        for r in np.unique(r_px):
            disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            out[r_px == r] = op(gt, disc, borderType=cv2.BORDER_REPLICATE)[r_px == r]
        return out

    def first_touch(self, frame) -> np.ndarray:
        """Per pixel, the depth along the optical axis of the highest true surface whose base-frame x/y lies within the
        cup's radius of the pixel's visible point (model/prior.py world_footprint on the true depth): the cup descends
        vertically, so beside a tall item, off the optical axis, an image disc reads the item's side instead."""
        import torch

        from cell.safety import cell_geometry
        from model.geometry import geometry_maps, native_grid
        from model.prior import WORLD_MARGIN, bins_extent, world_footprint

        gt = np.asarray(frame.ground_truth["depth"], np.float32)
        geom = cell_geometry(self.cfg)
        c = frame.intrinsics
        h, w = gt.shape
        m = geometry_maps(geom, {"fx": c.fx, "fy": c.fy, "ppx": c.ppx, "ppy": c.ppy}, *native_grid(h, w))
        top = world_footprint(torch.from_numpy(gt)[None, None], m["ray_x"][None], m["ray_y"][None], geom.T_base_cam,
                              self.cfg.gripper.cup_diameter / 2, bins_extent(geom.bins.values(), WORLD_MARGIN),
                              torch.tensor([float(np.nanmedian(gt))]))[0, 0].numpy()
        return np.where(np.isfinite(top), top, gt)

    def contact_depth(self, frame) -> np.ndarray:
        return self.first_touch(frame) + self.cfg.gripper.compression

    def predict(self, rgb, depth):
        assert depth is self.tap.frame.depth, "the oracle predicts for the frame the camera gave last"
        z = self.contact_depth(self.tap.frame) + self.bias
        return z, np.full(z.shape, self.sigma ** 2, np.float32)


def candidates(lp: PickLoop, frame, wall=(0.06, 1.0), min_height: float = -1.0, max_height: float = 1.0):
    """(u, v) pixels of the pick bin where the whole cup lands on one surface (the truth under its footprint
    varies by under 1 cm: a tilted top, not an edge), the sensor agrees with the truth within 1 cm, the target
    is `wall` (min, max) from the nearest wall, and the contact is `min_height`..`max_height` over the floor."""
    oracle = Oracle(lp.cfg)
    z = oracle.contact_depth(frame)
    gt = frame.ground_truth["depth"]
    # one surface in the image's disc, and nothing the rim would catch more than 1 cm above the point in the base frame
    flat = (oracle.footprint(frame, cv2.dilate) - oracle.footprint(frame) < 0.01) & (gt - oracle.first_touch(frame) < 0.01)
    b = lp.limits.bins[lp.state.pick_bin]
    h, w = gt.shape
    vv, uu = np.mgrid[0:h, 0:w]
    uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
    d = frame.depth.ravel()
    cam = frame.intrinsics
    pts, valid = deproject_pixels(uv, d, cam, lp.T_base_cam, float(b.lo[2]))
    contact, _ = deproject_pixels(uv, z.ravel(), cam, lp.T_base_cam, float(b.lo[2]))
    dist = np.min(b.half_xy - np.abs(b.local_xy(pts)), axis=1)
    height = contact[:, 2] - b.lo[2]
    with np.errstate(invalid="ignore"):
        ok = (valid & flat.ravel() & (np.abs(d - z.ravel()) < 0.01) & (dist >= wall[0]) & (dist <= wall[1])
              & (height >= min_height) & (height <= max_height))
    return uv[ok]


class PixelPolicy:
    """Pokes where `select(frame)` says (its first candidate unless told otherwise); `edit(frame, u, v)` may
    change the frame's depth there first (a hole, a mirror), as the sensor would have seen it."""

    def __init__(self, lp: PickLoop, select, edit=None):
        self.lp, self.select, self.edit = lp, select, edit

    def choose(self, frame, bin_box, T_base_cam, prediction=None) -> Grasp:
        u, v = self.select(frame)
        cam = frame.intrinsics
        d = np.array([frame.depth[int(v), int(u)]])
        pts, valid = deproject_pixels(np.array([[u, v]], float), d, cam, T_base_cam, float(bin_box.lo[2]))
        if self.edit is not None:  # after the target: it stays where the pixel was chosen, clear of the walls
            self.edit(frame, int(u), int(v))
        return Grasp((float(u), float(v)), pts[0], bool(valid[0]), "test")


def sim_loop(tmp_path, name: str = "sim", n_items: int = 4, **over):
    """A parked pick loop on the simulated cell of config/sim.yaml (a low pile of `n_items`, no early
    retracts), its sim cell and its log."""
    d = sim_dict()
    d["cell"]["data_dir"] = str(tmp_path / f"data-{name}")
    d["retrain"]["enabled"] = False
    d["sim"].update(n_items=[n_items, n_items], early_retract_fraction=0.0)
    for dotted, value in over.items():
        set_dotted(d, dotted, value)
    cfg = load_config(write_config(tmp_path, d, f"{name}.yaml"))
    robot = build_robot(cfg.robot)
    cell = build_sim_cell(cfg, robot=robot)
    store = Store.open(tmp_path / f"store-{name}", cell_id="t")
    events = []
    lp = PickLoop(cfg, Hardware(cell.camera, cell.arm, cell.gripper, cell.reset_bins, cell), store,
                  log=lambda e, **k: events.append((e, k)), sleep=lambda s: None, robot=robot)
    lp.park()
    lp.events, lp.cell, lp.tap = events, cell, Tap(cell.camera)
    return lp


def close(*loops) -> None:
    for lp in loops:
        lp.close()
        lp.store.close()


def records(lp: PickLoop):
    lp.writer.flush()
    return [r.poke() for r in lp.store.records()]


def spy_descents(lp: PickLoop) -> list[tuple[str, float]]:
    """(which, speed) of every descent the loop commands from now on: "fast" through SafeArm's approach, or as a
    guarded path's last segment (SafeArm.move_path, issue 26)."""
    seen = []
    approach, descend, path_move = lp.arm.approach_until_contact, lp.arm.descend_until_contact, lp.arm.move_path

    def fast(speed, travel, force):
        seen.append(("fast", speed))
        return approach(speed, travel, force)

    def path(waypoints, force=None, during=None):
        if force is not None:
            seen.append(("fast", waypoints[-1].speed))
        return path_move(waypoints, force, during)
    lp.arm.move_path = path

    def slow(speed, travel, force, gripper=None):
        seen.append(("slow", speed))
        return descend(speed, travel, force, gripper)
    lp.arm.approach_until_contact, lp.arm.descend_until_contact = fast, slow
    return seen


# ----------------------------------------------------------------------------------------- guided vs slow
@pytest.mark.parametrize("where", ["floor", "item"])
def test_a_guided_poke_lands_the_slow_descents_label_in_less_time(tmp_path, where):
    """Two identical cells (same seed, same frames), one guided by the oracle, one with the slow descent, poke
    the same pixel: the guided poke takes less simulated time, and its label is the slow one's within 2 mm."""
    guided, slow = sim_loop(tmp_path, "guided"), sim_loop(tmp_path, "slow", **{"descent.approach.guided": False})
    try:
        fg, fs = guided.capture(), slow.capture()
        assert np.array_equal(fg.depth, fs.depth, equal_nan=True)
        height = (-1.0, 0.02) if where == "floor" else (0.03, 0.16)
        uv = candidates(guided, fg, min_height=height[0], max_height=height[1])
        assert len(uv), f"no flat {where} pixel clear of the walls"
        u, v = uv[len(uv) // 2]
        guided.use_model(Oracle(guided.cfg, guided.tap, sigma=0.003), "oracle")
        times, labels = {}, {}
        for name, lp, frame in (("guided", guided, fg), ("slow", slow, fs)):
            grasp = PixelPolicy(lp, lambda f: (u, v)).choose(frame, lp.limits.bins["A"], lp.T_base_cam)
            t0 = lp.cell.world.time
            result, success, carried = lp._poke(grasp, frame)
            times[name] = lp.cell.world.time - t0
            labels[name] = (lp.robot.tooltip_position(result.q)[2], result.reason, success, carried, lp._approach)
        plan = labels["guided"][4]
        assert plan.guided and plan.source == "model" and not plan.overshoot and plan.fast_travel > 0.02
        assert labels["slow"][4].fallback == "disabled" and not labels["slow"][4].guided
        assert labels["guided"][1] == labels["slow"][1] != StopReason.TRAVEL_LIMIT
        assert abs(labels["guided"][0] - labels["slow"][0]) < 0.002, labels
        assert labels["guided"][2:4] == labels["slow"][2:4]  # the same seal, the same carry: the same rest of the poke
        assert times["guided"] < times["slow"] - 0.1, times
        print(f"\n{where}: simulated s per poke: slow {times['slow']:.2f}, guided {times['guided']:.2f} "
              f"(fast part {plan.fast_travel * 1000:.0f} mm at {guided.cfg.descent.approach.speed} m/s)")
    finally:
        close(guided, slow)


@pytest.mark.parametrize("start", ["place_bin", "camera_clear"])
def test_a_guided_poke_in_one_blended_path_takes_less_cell_time_than_stop_and_descend(tmp_path, start):
    """Issue 26: two identical guided cells poke the same pixel from the same start (over the place bin after a carry,
    or the camera-clear pose); one's arm runs the loop's path blended (the sim's move_path), the other's stops at travel
    height and descends (the contract's default, what a driver that cannot blend does: the motion before). The blended
    one takes less simulated time to the same label."""
    runs = {}
    for name in ("blended", "stops"):
        lp = sim_loop(tmp_path, name)
        if name == "stops":
            arm = lp.cell.arm
            arm.move_path = lambda path, force=None, during=None, arm=arm: Arm.move_path(arm, path, force, during)
        runs[name] = lp
    try:
        frames = {n: lp.capture() for n, lp in runs.items()}
        uv = candidates(runs["blended"], frames["blended"], min_height=0.03)
        assert len(uv), "no flat item pixel clear of the walls"
        u, v = uv[len(uv) // 2]
        out = {}
        for name, lp in runs.items():
            lp.use_model(Oracle(lp.cfg, lp.tap, sigma=0.003), "oracle")
            if start == "place_bin":
                lp._rise_and_go(*lp.bin_centre(lp.state.place_bin)[:2])
            grasp = PixelPolicy(lp, lambda f: (u, v)).choose(frames[name], lp.limits.bins["A"], lp.T_base_cam)
            t0 = lp.cell.world.time
            result, success, _ = lp._poke(grasp, frames[name])
            out[name] = (lp.cell.world.time - t0, lp.robot.tooltip_position(result.q)[2], result.reason, success, lp._approach)
        (tb, zb, rb, sb, pb), (ts, zs, rs, ss, ps) = out["blended"], out["stops"]
        assert pb.guided and ps.guided and not pb.overshoot and pb.fast_travel == pytest.approx(ps.fast_travel, abs=1e-3)
        assert (rb, sb) == (rs, ss) and abs(zb - zs) < 0.002
        assert tb < ts - 0.05, (tb, ts)
        print(f"\n{start}: simulated s per guided poke: stop-and-descend {ts:.2f}, one blended path {tb:.2f}")
    finally:
        close(*runs.values())


def test_every_overshoot_is_accounted_for(tmp_path):
    """An oracle that puts the surface 5 cm too deep where the sensor sees nothing (a hole wider than the cup and
    its footprint margin: neither the disagreement check nor the sensor's nearest reading bounds the model): the
    fast part meets the item above its stand-off. The label stands (the driver's reason, FK of the contact), and
    the loop counts, logs and records it."""
    lp = sim_loop(tmp_path)
    try:
        truth = Oracle(lp.cfg)
        lp.use_model(Oracle(lp.cfg, lp.tap, bias=0.05, sigma=0.003), "too-deep")
        chosen = {}

        def on_an_item(frame):
            uv = candidates(lp, frame, min_height=0.04)
            assert len(uv), "no flat item top clear of the walls"
            chosen["uv"], chosen["z_cam"] = uv[0], float(truth.contact_depth(frame)[int(uv[0][1]), int(uv[0][0])])
            return uv[0]
        lp.policy = PixelPolicy(lp, on_an_item, _wide_hole)
        lp.attempt()
        (rec,) = records(lp)
        a = rec.extra["approach"]
        assert a["guided"] and a["overshoot"] and a["source"] == "model" and a["model"] == "too-deep"
        assert a["contact_speed"] == lp.cfg.descent.approach.speed and a["fallback"] is None
        assert rec.reason == StopReason.FORCE.value and a["fast_travel"] == pytest.approx(rec.extra["travel"])
        assert lp.state.overshoots == 1 and lp.state.guided == 1
        (ev,) = [k for e, k in lp.events if e == "overshoot"]
        assert ev["speed"] == lp.cfg.descent.approach.speed
        # 5 cm too deep, minus the stand-off's 3 sigma + margin (1.9 cm): the item was ~3 cm above the stand-off.
        assert 0.02 < ev["above_standoff"] < 0.04 and rec.contact[2] - a["standoff_z"] == pytest.approx(ev["above_standoff"], abs=1e-4)
        assert abs(rec.z_cam - chosen["z_cam"]) < 0.002  # the label is where the cup really stopped
    finally:
        close(lp)


# --------------------------------------------------------------------------------------------- fallbacks
def _hole(frame, u, v):
    frame.depth[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3] = np.nan  # what a transparent item leaves


def _wide_hole(frame, u, v):
    frame.depth[max(v - 10, 0):v + 11, max(u - 10, 0):u + 11] = np.nan  # a glass wider than the cup and its margin


def _mirror(frame, u, v):
    frame.depth[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3] += 0.3  # a reflection: a surface 30 cm further away


FALLBACKS = {  # reason: (oracle sigma, oracle bias or None for no model, wall distance of the pixel, depth edit)
    "sigma": (0.05, 0.0, (0.06, 1.0), None),
    "disagreement": (0.003, 0.08, (0.06, 1.0), None),
    "wall": (0.003, 0.0, (0.019, 0.026), None),  # the rim under descent.approach.wall_clearance (1 cm) from a wall
    "hole": (None, None, (0.06, 1.0), _hole),
    "mirror": (None, None, (0.06, 1.0), _mirror),
}


def test_each_fallback_is_a_recorded_slow_descent(tmp_path):
    """A large sigma, a model far from the sensor, a target near a wall, and with no model a sensor hole or a
    mirror's reading from under the floor: each takes the slow descent from travel height (no fast part, every
    descent at descent.speed), and the record names the reason. Then one guided poke on the same loop,
    guided by the sensor alone (descent.approach.sensor_guided, off by default: then no_model)."""
    off = sim_loop(tmp_path, "off")
    try:
        off.policy = PixelPolicy(off, lambda f: candidates(off, f, max_height=0.05)[0])
        off.attempt()
        a = records(off)[-1].extra["approach"]
        assert a["fallback"] == "no_model" and not a["guided"] and off.state.guided == 0
    finally:
        close(off)
    # (The sensor's footprint without its margin: in a pile the widened disc, less k sensor sigmas, mostly leaves
    # no gain; the margin's own test is test_beside_an_item_the_sensors_nearest_reading_around_the_cup_bounds_...)
    lp = sim_loop(tmp_path, **{"descent.approach.sensor_guided": True, "descent.approach.footprint_margin": 0.0})
    try:
        seen = spy_descents(lp)
        slow = lp.cfg.descent.speed
        for reason, (sigma, bias, wall, edit) in FALLBACKS.items():
            lp.use_model(None if bias is None else Oracle(lp.cfg, lp.tap, bias, sigma), reason)
            lp.policy = PixelPolicy(lp, lambda f, wall=wall: candidates(lp, f, wall=wall)[0], edit)
            seen.clear()
            assert lp.attempt() is not None
            a = records(lp)[-1].extra["approach"]
            assert a["fallback"] == reason and not a["guided"] and a["standoff_z"] is None, (reason, a)
            assert a["fast_travel"] == 0.0 and not a["overshoot"] and a["contact_speed"] == slow
            assert seen and all(kind == "slow" and speed == slow for kind, speed in seen), (reason, seen)
            if bias is None:
                assert a["source"] == "sensor" and a["z_hat_cam"] is None and a["model"] is None
            else:
                assert a["source"] == "model" and a["sigma"] == pytest.approx(sigma) and a["model"] == reason
        # the sensor alone (no model, a depth it can trust): guided with descent.approach.sensor_sigma, 3-4.5 cm from a
        # wall, where the cup's rim clears it by more than wall_clearance (a blanket 5 cm once sent it slow)
        lp.use_model(None, None)
        lp.policy = PixelPolicy(lp, lambda f: candidates(lp, f, wall=(0.03, 0.045), max_height=0.05)[0])
        seen.clear()
        lp.attempt()
        a = records(lp)[-1].extra["approach"]
        assert a["guided"] and a["source"] == "sensor" and a["sigma"] == lp.cfg.descent.approach.sensor_sigma, a
        assert seen[0] == ("fast", lp.cfg.descent.approach.speed) and all(s == ("slow", slow) for s in seen[1:])
        assert lp.state.guided == 1 and lp.state.overshoots == 0 and not a["overshoot"]
    finally:
        close(lp)


# ------------------------------------------------------------------------------------------------- limits
def _config(tmp_path, **policy_approach):
    d = sim_dict()
    d["cell"]["data_dir"] = str(tmp_path / "data")
    d["descent"]["approach"] = {**d["descent"].get("approach", {}), **policy_approach}
    return load_config(write_config(tmp_path, d))


def test_check_config_flags_an_unsafe_approach(tmp_path):
    assert not [p for p in check_config(_config(tmp_path)) if "approach" in p]
    problems = check_config(_config(tmp_path, speed=0.3))
    assert any(p.startswith("descent.approach.speed:") and "safety.max_approach_speed 0.25" in p for p in problems), problems
    problems = check_config(_config(tmp_path, k=-1.0, margin=-0.01))
    assert any(p.startswith("descent.approach.k:") for p in problems), problems
    assert any(p.startswith("descent.approach.margin:") for p in problems), problems


class SpyArm:
    """An arm at travel height over the pick bin that records what reaches it."""

    def __init__(self, z: float):
        self.calls, self.pose = [], np.eye(4)
        self.pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
        self.pose[:3, 3] = (0.45, -0.2, z)

    def tcp_pose(self):
        return self.pose.copy()

    def descend_until_contact(self, *args):
        self.calls.append(args)
        return ContactResult(np.zeros(6), self.pose, 0.0, StopReason.TRAVEL_LIMIT, args[1])


def test_safe_arm_refuses_an_approach_faster_than_its_limit_before_the_driver_sees_it(tmp_path):
    cfg = _config(tmp_path)
    limits = SafetyLimits(cfg)
    spy = SpyArm(limits.travel_z)
    arm = SafeArm(spy, limits, build_robot(cfg.robot))
    s = cfg.safety
    with pytest.raises(SafetyViolation, match="max_approach_speed"):
        arm.approach_until_contact(s.max_approach_speed * 1.2, 0.1, 15.0)
    with pytest.raises(SafetyViolation, match="force threshold"):
        arm.approach_until_contact(s.max_approach_speed, 0.1, s.max_force * 2)
    with pytest.raises(SafetyViolation, match="workspace"):  # the segment is checked as a descent's is
        arm.approach_until_contact(s.max_approach_speed, 1.0, 15.0)
    with pytest.raises(SafetyViolation, match="speed"):  # the approach's speed is not a probe's
        arm.descend_until_contact(s.max_approach_speed, 0.1, 15.0)
    assert spy.calls == []
    arm.approach_until_contact(s.max_approach_speed, 0.1, 15.0)
    assert spy.calls == [(s.max_approach_speed, 0.1, 15.0, None)]  # guarded, the seal not watched
    # The simulated controller takes the fast speed only unwatched: a probe at it is refused there too.
    cell = build_sim_cell(cfg)
    with pytest.raises(SafetyViolation, match="descent speed"):
        cell.arm.descend_until_contact(s.max_approach_speed, 0.05, 15.0, cell.gripper)
    # Unwatched it goes, and its simulated time has the ramps a real descent's moveL has (1 m/s^2, as drivers.ur's):
    # 0.1 m of free air (home hangs the tool 0.25 m over the gap between the bins) at 0.25 m/s is 0.4 s + 0.25 s.
    t0 = cell.world.time
    res = cell.arm.descend_until_contact(s.max_approach_speed, 0.1, 15.0)
    assert res.reason == StopReason.TRAVEL_LIMIT and cell.world.time - t0 == pytest.approx(0.1 / 0.25 + 0.25 / 1.0)


# ------------------------------------------------------------------------------ through ur_rtde and the emulator
@pytest.fixture(scope="module")
def cfg_path(tmp_path_factory):
    d = sim_ur_dict(tmp_path_factory.mktemp("data"))
    d["sim"]["n_items"] = [4, 4]
    d["sim"]["early_retract_fraction"] = 0.0
    # The cup's own footprint bounds the stand-off, not a wider disc that may hold a taller neighbour: the stand-off
    # is then 3 sigma + 1 cm over the contact, which the test checks.
    d.setdefault("descent", {}).setdefault("approach", {})["footprint_margin"] = 0.0
    return write_config(tmp_path_factory.mktemp("cfg"), d, "ur.yaml")


# --world bins after emulator_fixtures' --world flat: the MuJoCo bin world, whose frames carry ground truth
cfg, emu = emulator_fixtures(time_scale=3.0, extra=("--world", "bins"))


def test_guided_pokes_through_ur_rtde_reach_the_stand_off_without_overshoot(emu, cfg, tmp_path):
    pytest.importorskip("rtde_control")
    from cell.hardware import build_hardware

    hw = build_hardware(cfg)
    hw.connect()
    store = Store.open(tmp_path / "store", cell_id="t")
    events = []
    try:
        lp = PickLoop(cfg, hw, store, log=lambda e, **k: events.append((e, k)))
        lp.use_model(Oracle(cfg, Tap(hw.camera), sigma=0.004), "oracle")
        rng = np.random.default_rng(0)
        # On items: the loop's probe ends compression under the floor, where the emulated cup is pressed too little
        # for the force threshold (a travel-limit label, guided or not).
        lp.policy = PixelPolicy(lp, lambda f: (uv := candidates(lp, f, min_height=0.02))[rng.integers(len(uv))])
        lp.park()
        for _ in range(3):
            assert lp.attempt() is not None
        lp.close()
        recs = [r.poke() for r in store.records()]
    finally:
        store.close()
        hw.close()
    assert len(recs) == 3 and lp.state.guided == 3 and lp.state.overshoots == 0
    assert not [e for e, _ in events if e == "overshoot"]
    for r in recs:
        a = r.extra["approach"]
        assert a["guided"] and not a["overshoot"] and a["source"] == "model" and a["model"] == "oracle"
        assert a["contact_speed"] == cfg.descent.speed and r.reason != "travel_limit", (a, r.contact, r.reason, r.extra["travel"], r.cmd, r.g)
        # The fast part ended at the stand-off (3 sigma + 1 cm over the predicted contact), the probe below it.
        assert a["fast_travel"] == pytest.approx(lp.limits.travel_z - a["standoff_z"], abs=0.002)
        assert 0.01 < a["standoff_z"] - r.contact[2] < 0.04, (a, r.contact)
        assert abs(r.z_cam - a["z_hat_cam"]) < 0.005  # the label where the oracle said


@pytest.mark.slow
def test_through_ur_rtde_a_guided_poke_in_one_path_takes_less_controller_time_than_stop_and_descend(emu, cfg, tmp_path):
    """Issue 26 through the real client: the same pixels poked with the driver's blended path (ur_rtde's moveL(path)
    and its upload) and with the contract's stop-and-descend (the motion before: a moveL to travel height over the
    target, then the guarded descent); the emulator's own clock per poke, capture to store, falls."""
    pytest.importorskip("rtde_control")
    from cell.hardware import build_hardware

    per = {}
    for mode in ("stops", "blended"):
        hw = build_hardware(cfg)
        hw.connect()
        if mode == "stops":
            arm = hw.arm
            arm.move_path = lambda path, force=None, during=None, arm=arm: Arm.move_path(arm, path, force, during)
        store = Store.open(tmp_path / f"store-{mode}", cell_id="t")
        try:
            lp = PickLoop(cfg, hw, store)
            lp.use_model(Oracle(cfg, Tap(hw.camera), sigma=0.004), "oracle")
            rng = np.random.default_rng(0)
            lp.policy = PixelPolicy(lp, lambda f, lp=lp, rng=rng: (uv := candidates(lp, f, min_height=0.02))[rng.integers(len(uv))])
            lp.park()
            times = []
            for _ in range(5):
                t0 = emu.admin("status")["time"]
                if lp.attempt() is not None and lp._approach is not None and lp._approach.guided:
                    times.append(emu.admin("status")["time"] - t0)
            lp.close()
        finally:
            store.close()
            hw.close()
        per[mode] = float(np.median(times))
    print(f"\nemulated s per guided poke through ur_rtde: stop-and-descend {per['stops']:.2f}, one path {per['blended']:.2f}")
    assert per["blended"] < per["stops"], per


def test_a_guided_poke_goes_down_where_the_ray_meets_the_predicted_surface(tmp_path):
    """A transparent item: the sensor sees a hole, so the grasp's target is where the pixel's ray meets the floor,
    centimetres from the item along the oblique ray. Guided by a model that knows the surface, the arm goes down
    where the ray meets the predicted surface: the contact lies on the pixel's ray at z-hat, not over the floor point."""
    lp = sim_loop(tmp_path)
    try:
        truth = Oracle(lp.cfg)
        lp.use_model(Oracle(lp.cfg, lp.tap, sigma=0.003), "truth")
        chosen = {}

        def on_a_tall_item(frame):
            uv = candidates(lp, frame, wall=(0.08, 1.0), min_height=0.05)
            assert len(uv), "no flat item top clear of the walls"
            chosen["uv"], chosen["z"] = uv[0], float(truth.contact_depth(frame)[int(uv[0][1]), int(uv[0][0])])
            return uv[0]
        class HoleFirst:  # the sensor saw a hole there: the target is where the ray meets the floor
            def choose(self, frame, bin_box, T_base_cam, prediction=None):
                u, v = on_a_tall_item(frame)
                _hole(frame, int(u), int(v))
                pts, valid = deproject_pixels(np.array([[u, v]], float), np.array([np.nan]),
                                              frame.intrinsics, T_base_cam, float(bin_box.lo[2]))
                chosen["grasp"] = Grasp((float(u), float(v)), pts[0], bool(valid[0]), "test")
                return chosen["grasp"]
        lp.policy = HoleFirst()
        lp.attempt()
        (rec,) = records(lp)
        a, grasp = rec.extra["approach"], chosen["grasp"]
        assert a["guided"] and not a["overshoot"] and not grasp.from_sensor
        frame_cam = lp.tap.frame.intrinsics
        on_ray, _ = deproject_pixels(np.array([chosen["uv"]], float), np.array([chosen["z"]]), frame_cam, lp.T_base_cam, 0.0)
        apart = float(np.linalg.norm(on_ray[0, :2] - grasp.target[:2]))
        assert apart > 0.01, f"the floor point is only {apart * 1000:.1f} mm from the item's: no test"
        assert np.allclose(a["xy"], on_ray[0, :2], atol=1e-6)
        assert np.linalg.norm(np.asarray(rec.contact[:2]) - on_ray[0, :2]) < 0.002  # went down on the ray at z-hat
    finally:
        close(lp)


class PixelOracle(Oracle):
    """A model that knows the true surface at each pixel but not the cup: z-hat is the pixel's own (at an item's
    edge, the floor beside it), as a network that has not learnt the footprint predicts there."""

    def predict(self, rgb, depth):
        z = self.tap.frame.ground_truth["depth"].astype(np.float32) + self.cfg.gripper.compression
        return z, np.full(z.shape, self.sigma ** 2, np.float32)


def test_beside_an_item_the_sensors_nearest_reading_around_the_cup_bounds_the_models_stand_off(tmp_path):
    """A pixel on the floor whose cup, centred there, lands on the item beside it: the model (sure of the floor,
    sigma 3 mm) would send the arm fast into the item (17 such overshoots in 853 guided consumer pokes of the full
    closed-loop bench). The sensor sees the item within the cup's footprint and its margin: the stand-off lies
    over it, and the fast part ends in free air."""
    lp = sim_loop(tmp_path, n_items=6)
    try:
        truth = Oracle(lp.cfg)
        lp.use_model(PixelOracle(lp.cfg, lp.tap, sigma=0.003), "pixel-only")
        chosen = {}

        def beside_an_item(frame):
            gt, b = frame.ground_truth["depth"], lp.limits.bins[lp.state.pick_bin]
            cup = truth.contact_depth(frame)  # where the cup centred at each pixel stops
            h, w = gt.shape
            vv, uu = np.mgrid[0:h, 0:w]
            uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
            cam = frame.intrinsics
            pts, valid = deproject_pixels(uv, frame.depth.ravel(), cam, lp.T_base_cam, float(b.lo[2]))
            dist = np.min(b.half_xy - np.abs(b.local_xy(pts)), axis=1)
            with np.errstate(invalid="ignore"):
                on_floor = valid & (pts[:, 2] - b.lo[2] < 0.005) & (np.abs(frame.depth.ravel() - gt.ravel()) < 0.005)
                ok = on_floor & (dist >= 0.07) & ((gt.ravel() - cup.ravel()) > 0.03)  # the rim meets an item 3 cm up
            assert ok.any(), "no floor pixel beside an item clear of the walls"
            chosen["uv"] = uv[np.flatnonzero(ok)[0]]
            return chosen["uv"]
        lp.policy = PixelPolicy(lp, beside_an_item)
        lp.attempt()
        (rec,) = records(lp)
        a = rec.extra["approach"]
        assert a["source"] == "model" and not a["overshoot"] and lp.state.overshoots == 0, a
        if a["guided"]:  # (or "no_gain": the item stands so high that the fast part would gain nothing)
            assert rec.contact[2] < a["standoff_z"], (rec.contact, a)
        else:
            assert a["fallback"] == "no_gain", a
    finally:
        close(lp)


@pytest.mark.parametrize("speed", [0.25, 0.5])
def test_the_sim_arm_protective_stops_a_contact_over_its_force_limit_as_the_real_arm_does(tmp_path, speed):
    """A guarded descent that meets an item at speed presses on for a control cycle and its braking: ~90 N at
    0.25 m/s (under a UR's 150 N force limit: a force stop), ~280 N at 0.5 m/s (a protective stop, as the emulator
    and the real controller give). The sim once stopped every contact gently, whatever the speed."""
    lp = sim_loop(tmp_path, **{"safety.max_approach_speed": 0.5})
    try:
        frame = lp.capture()
        u, v = candidates(lp, frame, min_height=0.03)[0]
        cam = frame.intrinsics
        b = lp.limits.bins[lp.state.pick_bin]
        top, _ = deproject_pixels(np.array([[u, v]], float), np.array([frame.depth[int(v), int(u)]]), cam,
                                  lp.T_base_cam, float(b.lo[2]))
        lp.arm.move_to(lp.travel_pose(*top[0, :2]), lp.speed, lp.accel)
        arm = lp.hw.arm
        travel = lp.limits.travel_z - float(b.lo[2])
        if speed <= 0.25:
            res = arm.descend_until_contact(speed, travel, 15.0, None)
            assert res.reason == StopReason.FORCE and not arm.is_protective_stopped()
        else:
            with pytest.raises(ProtectiveStop, match=r"over the arm's force limit of 150 N \(a contact at 0.5 m/s"):
                arm.descend_until_contact(speed, travel, 15.0, None)
            assert arm.is_protective_stopped()
            with pytest.raises(ProtectiveStop):  # until recovered, nothing moves
                arm.move_to(lp.travel_pose(*top[0, :2]), lp.speed, lp.accel)
            arm.recover()
            assert not arm.is_protective_stopped()
    finally:
        close(lp)
