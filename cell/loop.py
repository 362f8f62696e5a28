"""The pick loop: one poke per `attempt()`, from capture to a stored labelled tuple.

capture -> choose pixel -> deproject -> move above at travel height -> descend until contact -> FK of the
joint angles at contact -> contact point, its pixel g and camera-frame depth -> vacuum check -> lift ->
carry to the place bin and release on success -> store -> empty-bin check -> swap roles.
The loop talks to hardware only through the `drivers.base` contracts, and to the arm only through
`SafeArm`, so every command is checked before it reaches a driver.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cell.approach import Approach, plan_approach
from cell.config import Config
from cell.depth_model import Prediction, frame_key, predict_frame
from cell.frame_capture import FrameCapture
from cell.frame_reuse import FrameReuse
from cell.hardware import Hardware
from cell.labels import LabelModel
from cell.policy import EmptyBinDetector, Grasp, make_policy
from cell.safety import TOOL_DOWN, SafeArm, SafetyLimits
from drivers.base import ContactResult, DriverError, Frame, ItemHeld, StopReason, VacuumFault
from drivers.path import Waypoint
from kinematics import build_robot, contact_to_pixel
from store import AsyncWriter, Poke, PokeExtra, Store

AT_CLEAR_RAD = 1e-3  # joint distance under which the arm is already at the camera-clear pose
# m: the guided approach's path blends at travel height over the target within this (or 45 % of a segment, or 90 % of
# safety.clearance: the blend's curve stays above the bins' rims), so the arm does not stop there
PATH_BLEND = 0.05


@dataclass
class LoopState:
    """Everything `cell status` reports about the loop; persisted pieces live in the store's meta."""

    pick_bin: str = "A"
    episode: int = 0
    picks: int = 0
    successes: int = 0
    consecutive_failures: int = 0
    swaps: int = 0
    swaps_this_episode: int = 0
    guided: int = 0  # pokes whose approach went fast to a stand-off over the predicted surface (this run)
    overshoots: int = 0  # of those, contacts during the fast part: the surface was above the stand-off
    reused: int = 0  # pokes on a frame a missed poke left (cell.frame_reuse), with no capture of their own (this run)
    last_pick: dict[str, Any] = field(default_factory=dict)

    @property
    def place_bin(self) -> str:
        return "B" if self.pick_bin == "A" else "A"


class PickLoop:
    def __init__(self, cfg: Config, hw: Hardware, store: Store, log: Callable[..., None] = lambda *a, **k: None,
                 sleep: Callable[[float], None] = time.sleep, robot=None):
        self.cfg, self.hw, self.store, self.log = cfg, hw, store, log
        self.robot = robot or build_robot(cfg.robot)
        self.limits = SafetyLimits(cfg)
        self.labels = LabelModel.from_config(cfg)
        self.arm = SafeArm(hw.arm, self.limits, self.robot)
        self.policy = make_policy(cfg.policy)
        self.empty = EmptyBinDetector(cfg.empty_bin.depth_tolerance, cfg.policy.wall_margin)
        self._empty_source: str | None = None  # whose depth the last empty-bin check read (logged when it changes)
        self._empty_fallback_logged = False  # empty_source "model" without a prediction: said once
        self.T_base_cam = cfg.camera.T_base_cam.matrix()
        s = cfg.safety
        self.speed, self.accel, self.joint_accel = s.max_speed, s.max_acceleration, s.max_joint_acceleration
        self.state = LoopState(**store.get_meta_json("loop_state", {}))
        self.writer = AsyncWriter(store)
        self.homed = False  # the run's first motion (after connect, after a recover) is a joint move home
        self.frames = FrameCapture(cfg, hw, self.arm, self.robot, log, sleep)  # the camera's side of the loop
        self.reuse = FrameReuse()  # the frame a missed poke leaves
        # The promoted model (model.inference.Predictor or anything with predict(rgb, depth) -> (z, var)) and its
        # registry version: set by the daemon's hot load, None until a model is promoted.
        self.predictor, self.model_version = None, None
        self._prediction: tuple[tuple, Prediction] | None = None  # (frame key, its prediction)
        self._approach: Approach | None = None  # how the last poke went down (_poke)
        self._dropped = False  # the last carry lost its item on the way (_poke)

    def close(self) -> None:
        """Waits until every submitted record is on disk."""
        self.writer.close()

    # ------------------------------------------------------------------------------- bookkeeping
    def _save_state(self) -> None:
        s = self.state
        self.store.set_meta("loop_state", {"pick_bin": s.pick_bin, "episode": s.episode, "swaps": s.swaps,
                                           "swaps_this_episode": s.swaps_this_episode})

    def new_episode(self, pick_bin: str = "A") -> None:
        """After a bin reset: fresh items in `pick_bin`, a new episode number."""
        s = self.state
        if len(self.store) or s.picks:
            s.episode += 1
        s.pick_bin, s.consecutive_failures, s.swaps_this_episode = pick_bin, 0, 0
        self.frames.forget()  # the bins were refilled: a frame of the old pile is worthless
        self.reuse.forget()
        self._save_state()
        self.log("episode", episode=s.episode, pick_bin=pick_bin)

    def simulated_reset(self) -> None:
        """The sim operator's bin reset: re-drop items (seeded per episode) and start an episode."""
        self.new_episode("A")
        self.hw.reset_bins("A", seed=self.cfg.sim.seed + self.state.episode)

    # ---------------------------------------------------------------------------------- motions
    def travel_pose(self, x: float, y: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = TOOL_DOWN, (x, y, self.limits.travel_z)
        return T

    def _rise_and_go(self, x: float, y: float) -> None:
        p = self.arm.tcp_pose()[:3, 3]
        if p[2] < self.limits.travel_z - 1e-4:
            self.arm.move_to(self.travel_pose(p[0], p[1]), self.speed, self.accel)
        self.arm.move_to(self.travel_pose(x, y), self.speed, self.accel)

    @property
    def holding(self) -> bool:
        """An item hangs on the cup: from the lift that brought it out to its release over a bin."""
        return self.limits.holding

    def put_down(self) -> None:
        """Let go of a held item over a bin, never between them: where the tool is over a bin, there; else up to
        travel height and over the place bin, or back over the pick bin. If the arm cannot get over either, the
        vacuum stays on and ItemHeld says so: a person decides."""
        if not self.holding:
            return
        p = self.arm.tcp_pose()[:3, 3]
        over = [n for n, b in self.limits.bins.items() if b.inside_xy(p[None, :], self.limits.cup_radius)[0]]
        errors = []
        for name in over or [self.state.place_bin, self.state.pick_bin]:
            try:
                if name not in over:
                    self._rise_and_go(*self.bin_centre(name)[:2])
                self._release(name)
                self.log("put_down", bin=name)
                return
            except VacuumFault:
                raise  # released over the bin, but the seal still reads: a stuck item, the cup over a bin
            except DriverError as exc:
                errors.append(f"over bin {name}: {type(exc).__name__}: {exc}")
        where = np.round(self.arm.tcp_pose()[:3, 3], 3).tolist()
        self.log("item_held", at=where, errors=errors)
        raise ItemHeld(f"an item is held on the cup at {where} m with the vacuum on: the arm could not take it over a "
                       f"bin ({'; '.join(errors)}). Take it off the cup by hand, or clear the cause and `cell resume` "
                       "(the cell then puts it down over a bin)")

    def park(self) -> None:
        """At the camera-clear pose (out of the camera's view and of the operator's way at the bins), vacuum
        off: safe to leave for hours. Without a clear pose: above the middle of the bins, at travel height.
        A held item is put down over a bin first (`put_down`), never dropped where the arm happens to be."""
        self.put_down()
        self.hw.gripper.vacuum_off()
        self.frames.forget()  # whatever happens while parked (a bin reset, an operator's hand) is not in it
        self.reuse.forget()
        self.start_motion()
        if self.cfg.arm.camera_clear is not None:
            self.go_clear()
            return
        a, b = self.limits.bins["A"], self.limits.bins["B"]
        mid = (a.lo + a.hi + b.lo + b.hi) / 4
        self._rise_and_go(mid[0], mid[1])

    def recover(self) -> None:
        """Clear a protective stop; the next motion is the run's first again (a joint move home)."""
        self.arm.recover()
        self.homed = False

    def _rise(self) -> None:
        """Straight up to travel height, keeping the tool's orientation (out of a bin before a joint move)."""
        T = self.arm.tcp_pose()
        if T[2, 3] < self.limits.travel_z - 1e-4:
            T = T.copy()
            T[2, 3] = self.limits.travel_z
            self.arm.move_to(T, self.speed, self.accel)

    def start_motion(self) -> None:
        """The first motion of a run (after connect, after a recover) is a joint move to arm.home_q, so the
        Cartesian moves that follow start from a known configuration (IK branch, wrist turns), as a UR
        program's first moveJ does. From inside a bin the arm first rises straight up: a joint move from
        there could sweep the tool through a wall (SafeArm refuses such a path)."""
        if self.homed:
            return
        self._rise()
        self._move_joints(np.asarray(self.cfg.arm.home_q, float))
        self.homed = True
        self.log("home", q=[round(float(v), 4) for v in self.cfg.arm.home_q])

    def _move_joints(self, q: np.ndarray) -> None:
        """A joint move at safety.max_joint_speed, or slower where the tool would pass safety.max_speed."""
        self.arm.move_joints(q, self.arm.joint_move_speed(q), self.joint_accel)

    def go_clear(self) -> None:
        """To the camera-clear pose (arm.camera_clear), unless the arm is there already."""
        clear = self.cfg.arm.camera_clear
        if clear is None:
            return
        self.start_motion()
        if clear.q is not None:
            q = np.asarray(clear.q, float)
            if np.max(np.abs(self.arm.joint_positions() - q)) < AT_CLEAR_RAD:
                return
            self._rise()
            self._move_joints(q)
        else:
            T = clear.pose.matrix()
            if np.linalg.norm(self.arm.tcp_pose()[:3, 3] - T[:3, 3]) < 1e-3:
                return
            self._rise()
            self.arm.move_to(T, self.speed, self.accel)

    def bin_centre(self, name: str) -> np.ndarray:
        b = self.limits.bins[name]
        return (b.lo + b.hi) / 2

    # ------------------------------------------------------------------------------- one attempt
    def capture(self) -> Frame:
        """The frame for the next poke, taken with the arm out of the pick bin's view: the one captured at
        the place bin after the last carry (`FrameCapture.after_carry`), else one taken at the camera-clear pose
        once the arm stands still there, exposed after it stopped (`FrameCapture.after`)."""
        self.reuse.forget()
        ahead = self.frames.take_ahead(self.state.pick_bin)
        if ahead is not None:
            return ahead
        self.go_clear()
        return self.frames.after(self.frames.settled())

    def use_model(self, predictor, version: str | None) -> None:
        """From the next frame on, `predictor` drives the cell (None: back to the sensor alone)."""
        self.predictor, self.model_version, self._prediction = predictor, version, None

    def prediction(self, frame: Frame) -> Prediction | None:
        """The promoted model's depth and variance for `frame` (computed once per frame), or None without a
        model. A model that fails on a frame is logged and not used for it: the sensor alone still works."""
        predictor, key = self.predictor, frame_key(frame)
        if predictor is None:
            return None
        if self._prediction is not None and self._prediction[0] == key:
            return self._prediction[1]
        try:
            pred = predict_frame(predictor, frame, self.model_version)
        except Exception as exc:  # a model is an optimisation: a bad one must not stop the cell
            self.log("model_predict_failed", model=self.model_version, error=f"{type(exc).__name__}: {exc}")
            return None
        self._prediction = (key, pred)
        return pred

    def check_empty(self, frame: Frame) -> bool:
        """Is the pick bin empty, by `empty_bin.detection`: failures in a row, or (the "depth" criterion) next
        to nothing above its floor in the depth map `empty_bin.source` names (`_empty_depth`); with "auto" and
        a model, in the model's depth and the sensor's both."""
        p = self.cfg.empty_bin
        by_failures = self.state.consecutive_failures >= p.after_failures
        by_depth, source, raised = False, None, None
        if p.detection != "failures":
            bin_box = self.limits.bins[self.state.pick_bin]
            depth, source = self._empty_depth(frame)
            raised = self.empty.raised_fraction(depth, frame, bin_box, self.T_base_cam)
            by_depth = raised < self.empty.max_fraction
            if by_depth and source == "model" and p.source == "auto":
                # auto: the model may only veto "empty" (it sees the glass and mirrors the sensor misses); a bin the
                # sensor sees items in is not empty whatever the model says, so a poor model cannot swap for ever.
                sensed = self.empty.raised_fraction(frame.depth, frame, bin_box, self.T_base_cam)
                if sensed >= self.empty.max_fraction:
                    by_depth, source, raised = False, "sensor", sensed
            if source != self._empty_source:
                self._empty_source = source
                self.log("empty_source", source=source, model=self.model_version if source == "model" else None)
        empty = {"failures": by_failures, "depth": by_depth, "any": by_failures or by_depth}[p.detection]
        if empty:
            self.log("bin_empty", bin=self.state.pick_bin, by_failures=by_failures, by_depth=by_depth, source=source,
                     raised_fraction=None if raised is None else round(raised, 4))
        return empty

    def _empty_depth(self, frame: Frame) -> tuple[np.ndarray, str]:
        """(depth map, "model" or "sensor") for the empty-bin check: the promoted model's z-hat, which sees the
        transparent and mirrored items the sensor misses, unless `empty_bin.source` says sensor or there
        is no prediction for the frame."""
        wanted = self.cfg.empty_bin.source
        pred = None if wanted == "sensor" else self.prediction(frame)
        if pred is not None:
            self._empty_fallback_logged = False
            return pred.z, "model"
        if wanted == "model" and not self._empty_fallback_logged:
            self._empty_fallback_logged = True
            self.log("empty_source_fallback", note="empty_bin.source is model, but there is no model prediction: "
                     "the sensor's depth decides until there is")
        return frame.depth, "sensor"

    def swap_bins(self) -> None:
        s = self.state
        s.pick_bin, s.consecutive_failures = s.place_bin, 0
        self.reuse.forget()
        s.swaps += 1
        s.swaps_this_episode += 1
        self._save_state()
        self.log("swap", pick_bin=s.pick_bin, swaps=s.swaps)
        n = self.cfg.sim.auto_reset_after_swaps
        if self.hw.reset_bins is not None and n and s.swaps_this_episode >= n:
            self.simulated_reset()

    def _frame_and_grasp(self) -> tuple[Frame, list, float | None, Grasp] | None:
        """The frame for the next poke, the base x/y of the pokes it served before (`cell.frame_reuse`: none for a
        fresh one), the camera's clock when it was taken up, and the policy's grasp on it; None: the pick bin is
        empty. A frame a missed poke left serves only a grasp away from the pokes made on it; else a fresh one."""
        # A recorded camera (no live clock: replay) plays one frame per record, each record its own, reused or not.
        live = self.hw.camera.clock() is not None
        left = self.reuse.frame(self.cfg.arm, self.state.pick_bin) if live else None
        for frame, poked in ([left] if left is not None else []) + [(None, [])]:
            if frame is None:
                frame = self.capture()
            taken = self.hw.camera.clock()
            if self.check_empty(frame):
                return None
            grasp = self.policy.choose(frame, self.limits.bins[self.state.pick_bin], self.T_base_cam,
                                       self.prediction(frame))
            if not poked or self.reuse.allows(self.cfg.arm, grasp.target[:2]):
                return frame, poked, taken, grasp
        raise AssertionError("unreachable: the last frame tried is a fresh one")

    def attempt(self) -> dict[str, Any] | None:
        """One poke. Returns the stored record's summary, or None when the bins were swapped instead."""
        self.put_down()  # an item still held from an attempt a fault interrupted
        chosen = self._frame_and_grasp()
        if chosen is None:
            self.swap_bins()
            return None
        frame, poked, taken, grasp = chosen
        self.reuse.forget()  # until this poke is known to have missed
        self._timed_out = None
        try:
            result, success, carried = self._poke(grasp, frame)
        except DriverError as exc:
            self._store_timed_out(frame, grasp, exc)
            raise
        poke, summary = self._label(frame, grasp, result, success)
        poke.extra.update(PokeExtra(carried=carried, dropped=self._dropped, frame_reused=len(poked)))
        if taken is not None:
            poke.extra.update(PokeExtra(attempt_timestamp=float(taken)))
        self._count_approach(poke)
        uid = self.writer.submit(poke)
        if not carried:
            self.reuse.after_miss(self.cfg.arm, self.state.pick_bin, frame, poked, poke.contact[:2])
        s = self.state
        s.picks += 1
        s.successes += int(success)
        s.reused += int(bool(poked))
        # "Empty" means nothing comes out any more, so only a carried item resets the count.
        s.consecutive_failures = 0 if carried else s.consecutive_failures + 1
        s.last_pick = {"uid": uid, "carried": carried, **summary}
        self.log("pick", **s.last_pick)
        if carried:
            self.frames.after_carry(self.state.pick_bin)
        return s.last_pick

    def _store_timed_out(self, frame: Frame, grasp: Grasp, exc: DriverError) -> None:
        """A descent that ended on its timeout is a label all the same (y = 0, reason timeout): store it
        before the error that followed (e.g. the speed slider still at 0 for the lift) stops the cell."""
        cut = self._timed_out
        if cut is None:
            return
        poke, summary = self._label(frame, grasp, cut, False)
        poke.extra.update(PokeExtra(carried=False, interrupted=f"{type(exc).__name__}: {exc}"))
        self._count_approach(poke)
        uid = self.writer.submit(poke)
        self.state.picks += 1
        self.state.consecutive_failures += 1
        self.log("pick", uid=uid, carried=False, interrupted=str(exc), **summary)

    def _count_approach(self, poke: Poke) -> None:
        """The approach the poke took into its record (poke.extra["approach"]), and into the session's counters."""
        plan = self._approach
        poke.extra.update(PokeExtra(approach=None if plan is None else plan.record()))
        if plan is not None:
            self.state.guided += int(plan.guided)
            self.state.overshoots += int(plan.overshoot)

    def _plan_approach(self, frame: Frame, grasp: Grasp) -> Approach:
        """How to go down at the commanded pixel (cell.approach.plan_approach) with the promoted model's prediction."""
        return plan_approach(frame, grasp, self.prediction(frame), self.cfg.descent, self.limits.bins[self.state.pick_bin],
                             self.T_base_cam, self.limits.travel_z, self.cfg.gripper.cup_diameter)

    def _path_approach(self, plan: Approach, name: str) -> ContactResult:
        """The guided approach in one motion (SafeArm.move_path): from where the arm is (over the place bin after a
        carry, the camera-clear pose) through travel height over the target (up first where the arm is below it,
        stopping there), blended there so the arm does not stop, and down at descent.approach.speed to the stand-off,
        the descent guarded on the force as approach_until_contact's. Before the path, the vacuum off, a seal read is a
        switch stuck high (nothing is held, nothing falls). The vacuum goes on once the tool is over the pick bin (not
        at the place bin: an item just let go may still hang on the cup's last vacuum there), so it builds on the way
        down and an item stuck on the cup shows at the stand-off, over the pick bin. Then as `_fast_outcome`."""
        a, p, g = self.cfg.descent.approach, self.cfg.descent, self.hw.gripper
        if g.has_seal():
            raise VacuumFault("the vacuum switch reads a seal with the vacuum off, before the approach (the switch stuck "
                              "high?): check the cup and the switch, then `cell resume`")
        pick, on = self.limits.bins[name], [False]

        def vacuum_over_the_pick_bin() -> None:
            if not on[0] and pick.inside_xy(self.arm.tcp_pose()[None, :3, 3])[0]:
                g.vacuum_on()
                on[0] = True
        vacuum_over_the_pick_bin()
        T0, z = self.arm.tcp_pose(), self.limits.travel_z
        over = self.travel_pose(*plan.xy)
        down = over.copy()
        down[2, 3] = plan.standoff_z
        corners = [T0]
        if T0[2, 3] < z - 1e-4:
            up = T0.copy()
            up[2, 3] = z
            corners.append(up)  # straight up, stopping at the top: no corner cut out of a bin
        corners += [over, down]
        seg = [float(np.linalg.norm(corners[i + 1][:3, 3] - corners[i][:3, 3])) for i in range(len(corners) - 1)]
        r = min(PATH_BLEND, 0.45 * seg[-2], 0.45 * seg[-1], 0.9 * self.limits.s.clearance)
        r = r if r >= 1e-3 else 0.0
        path = [Waypoint(T, self.speed, self.accel) for T in corners[1:-2]]
        path += [Waypoint(over, self.speed, self.accel, r), Waypoint(down, float(a.speed), self.accel)]
        fast = self.arm.move_path(path, p.force_threshold, vacuum_over_the_pick_bin)
        if not on[0]:
            g.vacuum_on()  # (a driver that calls during() only after the path)
        if fast is None:  # at the stand-off
            q = self.arm.joint_positions()
            fast = ContactResult(q, self.arm.tcp_pose(), 0.0, StopReason.TRAVEL_LIMIT, 0.0)
        fast.travel = max(float(z - fast.tcp_pose[2, 3]), 0.0)  # the fast part's: from travel height
        return self._fast_outcome(plan, fast, name)

    def _fast_outcome(self, plan: Approach, fast: ContactResult, name: str) -> ContactResult:
        """Ending at the stand-off the cup is in free air: a seal read there pauses the cell. A contact on the way is
        an overshoot (the surface was above the stand-off): its label stands, and it is counted, logged and recorded."""
        a, g = self.cfg.descent.approach, self.hw.gripper
        plan.fast_travel = float(fast.travel)
        if fast.reason == StopReason.TRAVEL_LIMIT:
            if g.has_seal():
                g.vacuum_off()
                raise VacuumFault(f"the vacuum reads a seal with the cup in free air at the stand-off over bin {name} "
                                  "(an item stuck on the cup, or the vacuum switch stuck high): check the cup and the "
                                  "switch, then `cell resume`")
        elif fast.reason in (StopReason.FORCE, StopReason.VACUUM_SEAL):
            plan.overshoot, plan.contact_speed = True, float(a.speed)
            above = float(self.robot.tooltip_position(fast.q)[2]) - plan.standoff_z
            self.log("overshoot", speed=a.speed, above_standoff=round(above, 4), reason=fast.reason.value,
                     source=plan.source, model=plan.model, z_hat_cam=plan.z_hat_cam, sigma=plan.sigma)
        return fast

    def _poke(self, grasp: Grasp, frame: Frame | None = None):
        """Returns (contact result, y = seal at contact, whether an item came along on the lift); how it went
        down (`_plan_approach` on `frame`; without one the slow descent) is left in `self._approach`.

        The vacuum takes time to build (ejector, hose and switch: 50-300 ms), so `y` is decided at the
        contact pose after up to `gripper.seal_wait_s`, not at the instant the descent stopped. A seal read
        with the cup in free air is never a label: at travel height, at the rim or at the stand-off it pauses
        the cell (VacuumFault); on the way down to the rim (or fast to the stand-off) it is not watched at all."""
        p, g, gc = self.cfg.descent, self.hw.gripper, self.cfg.gripper
        name = self.state.pick_bin
        b = self.limits.bins[name]
        if frame is not None:
            plan = self._plan_approach(frame, grasp)
        else:
            plan = Approach(False, "no_frame", None, None, None, None, None, contact_speed=float(p.speed))
        self._approach = plan
        first = None
        if plan.guided:
            first = self._path_approach(plan, name)
        else:
            self._rise_and_go(*grasp.target[:2])
            g.vacuum_on()
            if g.has_seal():
                g.vacuum_off()  # over the pick bin: a stuck item falls back where it came from
                raise VacuumFault(f"the vacuum reads a seal before the descent, with the cup in free air over bin {name} "
                                  "(an item stuck on the cup, or the vacuum switch stuck high): check the cup and the "
                                  "switch, then `cell resume`")
        # Down to the rim the seal is not watched: nothing in the bin can be touched above its rim but an item
        # standing up out of it, which the force still stops on (and which may then seal, below).
        above = self.limits.travel_z - b.hi[2]
        if not plan.guided and above > 1e-4:
            first = self.arm.descend_until_contact(p.speed, above, p.force_threshold, None)
            if first.reason == StopReason.TRAVEL_LIMIT and g.has_seal():
                g.vacuum_off()
                raise VacuumFault(f"the vacuum reads a seal with the cup in free air at the rim of bin {name} (an item "
                                  "stuck on the cup, or the vacuum switch stuck high): check the cup and the switch, "
                                  "then `cell resume`")
        if first is None or first.reason == StopReason.TRAVEL_LIMIT:
            # Probe down to just under the floor (from the rim, or the stand-off): the cup's compliance absorbs the
            # last millimetres.
            travel = self.arm.tcp_pose()[2, 3] - b.lo[2] + gc.compression
            result = self.arm.descend_until_contact(p.speed, travel, p.force_threshold, g)
            if first is not None:
                result.travel += first.travel
        else:
            result = first
        self._timed_out = result if result.reason == StopReason.TIMEOUT else None  # stored even if what follows fails
        success = g.wait_seal(gc.seal_wait_s)  # at the contact pose: the seal may still be building
        self._rise_and_go(*self.arm.tcp_pose()[:2, 3])
        # A seal on the bin floor (or an item too heavy to hold) lets go on the lift: the label is still a
        # success (the cup sealed where it touched), but nothing was picked.
        carried = success and g.has_seal()
        self._dropped = False
        if carried:
            self.limits.holding = True  # from here on the guard keeps the item clear of the rims too
            held = g.held_mass()
            self.arm.hold_mass(self.cfg.gripper.item_mass_kg if held is None else held)
            target = self.travel_pose(*self.bin_centre(self.state.place_bin)[:2])
            watch = self.frames.carry_watch(target, self.state.pick_bin)
            if watch is None:
                self.arm.move_to(target, self.speed, self.accel)
            else:
                self.arm.move_to_while(target, self.speed, self.accel, watch)
            if not g.has_seal():  # the vacuum was lost on the way: the item fell somewhere on the carry
                self._dropped = True
                self.log("dropped", note="item lost its seal on the way to the place bin",
                         at=np.round(self.arm.tcp_pose()[:3, 3], 3).tolist())
            self._release(self.state.place_bin)
        else:
            g.vacuum_off()
        return result, success, carried

    def _release(self, bin_name: str) -> None:
        """Let go over bin `bin_name`: valve off, the blow-off (if fitted) for `gripper.release_s`, and the seal
        must read gone within `gripper.release_timeout_s` before the arm leaves (VacuumFault otherwise)."""
        g, gc = self.hw.gripper, self.cfg.gripper
        g.vacuum_off()
        if gc.blowoff_output is not None:
            g.blow_off(gc.release_s)
        if not g.wait_seal(gc.release_timeout_s, sealed=False):  # still held, perhaps: the guard keeps minding it
            raise VacuumFault(f"the seal still reads {gc.release_timeout_s:g} s after releasing over bin "
                              f"{bin_name} (an item stuck on the cup, or the vacuum switch stuck high): "
                              "check the cup and the switch, then `cell resume`")
        self.limits.holding = False
        self.arm.hold_mass(0.0)

    def _label(self, frame: Frame, grasp: Grasp, result, success: bool) -> tuple[Poke, dict[str, Any]]:
        """The paper's tuple, and a summary for the log: FK of the joint angles at contact gives the label,
        never the commanded pose, moved along the tool's axis by how much less than a force stop this stop pressed
        the cup (cell.labels), so that the label's bias does not depend on how the poke ended."""
        shift = self.labels.shift(result.reason, result.force)
        contact = self.robot.tooltip_position(result.q)
        if shift:
            contact = contact + shift * self.robot.fk(result.q)[:3, 2]
        cam = frame.intrinsics
        g, z_cam = contact_to_pixel(contact, self.T_base_cam, cam)
        gt = result.ground_truth
        gt_z_cam = None
        if "surface_z" in gt:
            _, gt_z_cam = contact_to_pixel([contact[0], contact[1], gt["surface_z"]], self.T_base_cam, cam)
        poke = Poke(
            rgb=frame.rgb, depth=frame.depth, g=(float(g[0]), float(g[1])), y=int(success), z=float(contact[2]),
            z_cam=z_cam, time=time.time(), episode=self.state.episode, bin=self.state.pick_bin,
            intrinsics=frame.intrinsics.to_dict(), T_base_cam=self.T_base_cam, cmd=(grasp.pixel[0], grasp.pixel[1]),
            contact=contact, q=result.q, force=float(result.force), vacuum=float(result.vacuum),
            reason=result.reason.value, gt_z_cam=gt_z_cam, gt_depth=frame.ground_truth.get("depth"),
            gt_seg=frame.ground_truth.get("segmentation"),
            extra={"frame_number": frame.frame_number, "camera_serial": frame.serial,
                   "frame_timestamp": float(frame.timestamp), "frame_timestamp_domain": frame.timestamp_domain,
                   "from_sensor": grasp.from_sensor, "policy": grasp.policy,
                   "travel": float(result.travel), "backdated_s": float(result.backdated_s), "label_shift": shift,
                   **{k: v for k, v in gt.items() if isinstance(v, (str, int, float, type(None)))}},
        )
        summary = {"episode": self.state.episode, "bin": self.state.pick_bin, "y": int(success),
                   "reason": result.reason.value, "g": [round(float(g[0]), 1), round(float(g[1]), 1)],
                   "z_cam": round(z_cam, 4)}
        return poke, summary

    def poke_at(self, grasp: Grasp, frame: Frame, bin_name: str) -> tuple[Poke, dict[str, Any]]:
        """One poke at a place a person chose (`cell poke`): the loop's own approach, descent, seal wait, lift
        and carry (`_poke`) in bin `bin_name` ("A" or "B"), labelled from `frame` (captured before it) as
        `attempt` labels; nothing is stored, counted or saved in the loop's state."""
        self.reuse.forget()
        chosen, self.state.pick_bin = self.state.pick_bin, bin_name
        try:
            result, success, carried = self._poke(grasp, frame)
            poke, summary = self._label(frame, grasp, result, success)
        finally:
            self.state.pick_bin = chosen
        poke.extra.update(PokeExtra(carried=carried, dropped=self._dropped, approach=self._approach.record()))
        return poke, {**summary, "carried": carried}
