"""A blended linear path: the waypoints of `Arm.move_path` and the geometry and timing a UR controller gives them.

URScript's `movel(pose, a, v, r)` moves the tool in a straight line to `pose` at up to `v` m/s and `a` m/s^2; with a
blend radius `r` > 0 the arm does not stop there: once within `r` of the waypoint it turns onto the next segment.
ur_rtde 1.6.5's `moveL(path)` sends one such movel per waypoint [x, y, z, rx, ry, rz, v, a, r]. The controller
refuses blends that overlap ("Blends cannot overlap": the UR manual, Fixed Waypoint) or that take more than half a
segment; the last waypoint is a stop (r = 0). `check_blends` is that rule, for the UR emulator, the sim and the guard.

The geometry here: each blend is a quadratic Bezier from `r` before the corner to `r` after it, with the corner as
its control point (it stays within `r` of the waypoint and inside the corner's triangle, as a UR's Cartesian blend
does); the speed along the path is a trapezoid per segment, the arm slowing at a blend only to the slower of the two
segments' speeds and to a standstill at an unblended waypoint and at the end. Orientation follows each segment's
progress (a rotation about a fixed axis, as movel's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinematics.transforms import matrix_to_rotvec, rotvec_to_matrix

SAMPLE_STEP = 0.002  # m between the path's sampled points (the guard's and the emulator's look-up)
ROT_RADIUS = 0.1  # m: a rotation of 1 rad counts as this much tool travel (as the emulator's movel)


class PathError(ValueError):
    """A path a controller refuses (a bad blend, too few waypoints, a non-finite number)."""


@dataclass(frozen=True)
class Waypoint:
    """One movel of a path: to `pose` (4x4 T_base_tool) at up to `speed` m/s and `acceleration` m/s^2, blending
    into the next one within `blend` m of it (0: stop here; the last waypoint always stops)."""

    pose: np.ndarray
    speed: float
    acceleration: float
    blend: float = 0.0

    def row(self) -> list[float]:
        """ur_rtde's path entry: [x, y, z, rx, ry, rz, speed, acceleration, blend]."""
        T = np.asarray(self.pose, float)
        return [*map(float, T[:3, 3]), *map(float, matrix_to_rotvec(T[:3, :3])), float(self.speed),
                float(self.acceleration), float(self.blend)]


def check_blends(start: np.ndarray, path, what: str = "move_path") -> None:
    """Raise PathError (one line, naming the waypoint) where the controller would refuse `path` from `start` (a
    4x4 or a position): blends that overlap, a blend over half a segment, a blend on the last waypoint."""
    if len(path) == 0:
        raise PathError(f"{what}: a path needs at least one waypoint")
    pts = [np.asarray(start, float)[:3, 3] if np.ndim(start) == 2 else np.asarray(start, float)[:3]]
    for i, w in enumerate(path):
        T = np.asarray(w.pose, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise PathError(f"{what}: waypoint {i}'s pose must be a finite 4x4 matrix")
        for name, v in (("speed", w.speed), ("acceleration", w.acceleration)):
            if not (np.isfinite(v) and v > 0):
                raise PathError(f"{what}: waypoint {i}'s {name} must be a positive number, got {v}")
        if not (np.isfinite(w.blend) and w.blend >= 0):
            raise PathError(f"{what}: waypoint {i}'s blend radius must be >= 0 m, got {w.blend}")
        pts.append(T[:3, 3])
    if path[-1].blend > 0:
        raise PathError(f"{what}: the last waypoint ({len(path) - 1}) has a blend radius {path[-1].blend:g} m: a path "
                        "ends at a stop (r = 0)")
    seg = [float(np.linalg.norm(pts[i + 1] - pts[i])) for i in range(len(path))]
    for i, w in enumerate(path[:-1]):
        nxt = path[i + 1].blend
        if w.blend + nxt > seg[i + 1] + 1e-9:
            raise PathError(f"{what}: waypoint {i}'s blend radius {w.blend:g} m and waypoint {i + 1}'s {nxt:g} m overlap "
                            f"on their {seg[i + 1]:.4f} m segment (blends cannot overlap)")
        half = min(seg[i], seg[i + 1]) / 2
        if w.blend > half + 1e-9:
            raise PathError(f"{what}: waypoint {i}'s blend radius {w.blend:g} m is more than half a segment "
                            f"({half:.4f} m of {min(seg[i], seg[i + 1]):.4f} m)")


def _piece(L: float, v0: float, vmax: float, v1: float, a: float) -> tuple[float, float, float, float]:
    """(duration, peak speed, time accelerating, time cruising) of a move of L m from v0 to v1 at up to vmax."""
    vp = min(vmax, float(np.sqrt(max(a * L + (v0 * v0 + v1 * v1) / 2, 0.0))))
    vp = max(vp, v0, v1)
    ta, td = (vp - v0) / a, (vp - v1) / a
    cruise = max(L - (vp * vp - v0 * v0) / (2 * a) - (vp * vp - v1 * v1) / (2 * a), 0.0)
    tc = cruise / vp if vp > 0 else 0.0
    return ta + tc + td, vp, ta, tc


class BlendedPath:
    """The tool's path from `start` (4x4) through `path` (Waypoints) as a controller runs it (`check_blends` first):
    `pose_at(t)` where the tool is `t` s after the start, `duration`, `points` (N x 3, SAMPLE_STEP apart) for the
    guard, and the arc length `s_descent` where the final straight stretch begins (after the last blend)."""

    def __init__(self, start: np.ndarray, path, what: str = "move_path"):
        check_blends(start, path, what)
        self.start = np.asarray(start, float)
        Ts = [self.start] + [np.asarray(w.pose, float) for w in path]
        n = len(path)
        pos = [T[:3, 3] for T in Ts]
        # Each segment i (Ts[i] -> Ts[i+1]) runs straight from the end of the blend at its start to the start of the
        # blend at its end; a blend joins them. Samples: (position, segment, progress 0..1 on that segment).
        r = [0.0] + [w.blend for w in path]  # r[i]: the blend at Ts[i]
        pts, segs, us, straight = [], [], [], []
        for i in range(n):
            d = pos[i + 1] - pos[i]
            L = float(np.linalg.norm(d))
            rot = float(np.linalg.norm(matrix_to_rotvec(Ts[i][:3, :3].T @ Ts[i + 1][:3, :3]))) * ROT_RADIUS
            u0 = r[i] / L if L > 0 else 0.0
            u1 = 1.0 - (r[i + 1] / L if L > 0 else 0.0)
            k = max(2, int(np.ceil(max(L * (u1 - u0), rot) / SAMPLE_STEP)) + 1)
            for u in np.linspace(u0, u1, k)[(1 if pts else 0):]:
                pts.append(pos[i] + u * d), segs.append(i), us.append(u), straight.append(True)
            if i + 1 < n and r[i + 1] > 0:  # the blend round Ts[i+1]
                d2 = pos[i + 2] - pos[i + 1]
                L2 = float(np.linalg.norm(d2))
                a_, c_, b_ = pos[i + 1] - r[i + 1] * d / L, pos[i + 1], pos[i + 1] + r[i + 1] * d2 / L2
                k = max(3, int(np.ceil(2 * r[i + 1] / SAMPLE_STEP)) + 1)
                for t in np.linspace(0.0, 1.0, k)[1:-1]:
                    pts.append((1 - t) ** 2 * a_ + 2 * (1 - t) * t * c_ + t * t * b_), straight.append(False)
                    # orientation: the first half finishes segment i, the second starts segment i+1
                    if t < 0.5:
                        segs.append(i), us.append(u1 + (1.0 - u1) * 2 * t)
                    else:
                        segs.append(i + 1), us.append((2 * t - 1.0) * r[i + 1] / L2)
        self.points = np.array(pts)
        self._segs, self._us, self._Ts = np.array(segs), np.array(us), Ts
        step = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        # a segment that only turns the tool still takes time: its rotation counts as travel
        for j in np.nonzero(step < 1e-12)[0]:
            i = self._segs[j + 1]
            turn = float(np.linalg.norm(matrix_to_rotvec(Ts[i][:3, :3].T @ Ts[i + 1][:3, :3])))
            du = abs(self._us[j + 1] - self._us[j]) if self._segs[j] == i else 0.0
            step[j] = turn * ROT_RADIUS * du
        self.s = np.concatenate([[0.0], np.cumsum(step)])
        self.length = float(self.s[-1])
        # Pieces of the speed profile: segment i's samples (its blend halves included), capped at its speed,
        # entered and left at the junction speeds (a blend: the slower of the two segments; a stop: 0).
        bounds = [0.0]
        for i in range(n - 1):
            idx = np.nonzero(self._segs == i + 1)[0]
            bounds.append(float(self.s[idx[0]]) if len(idx) else bounds[-1])
        bounds.append(self.length)
        vmax = [float(w.speed) for w in path]
        acc = [float(w.acceleration) for w in path]
        vj = [0.0] + [min(vmax[i], vmax[i + 1]) if path[i].blend > 0 else 0.0 for i in range(n - 1)] + [0.0]
        lens = [bounds[i + 1] - bounds[i] for i in range(n)]
        for i in range(n):  # forward: what the arm can speed up to
            vj[i + 1] = min(vj[i + 1], float(np.sqrt(vj[i] ** 2 + 2 * acc[i] * lens[i])))
        for i in range(n - 1, -1, -1):  # backward: what it can brake from
            vj[i] = min(vj[i], float(np.sqrt(vj[i + 1] ** 2 + 2 * acc[i] * lens[i])))
        self._pieces = []
        t = 0.0
        for i in range(n):
            T_i, vp, ta, tc = _piece(lens[i], vj[i], vmax[i], vj[i + 1], acc[i])
            self._pieces.append((t, T_i, bounds[i], lens[i], vj[i], vp, vj[i + 1], acc[i], ta, tc))
            t += T_i
        self.duration = t
        # Where the final straight stretch begins: the last segment's first sample.
        last = np.nonzero((self._segs == n - 1) & np.array(straight))[0]
        self.s_descent = float(self.s[last[0]]) if len(last) else 0.0

    def segment_of_points(self) -> np.ndarray:
        """For each of `points`, the index of the waypoint it is on the way to (a blend's first half: the corner's)."""
        return self._segs.copy()

    def s_at(self, t: float) -> float:
        """Arc length covered `t` s after the start."""
        if t >= self.duration:
            return self.length
        for t0, T_i, s0, L, v0, vp, _v1, a, ta, tc in self._pieces:
            if t <= t0 + T_i:
                x = t - t0
                if x < ta:
                    return s0 + v0 * x + 0.5 * a * x * x
                d_acc = v0 * ta + 0.5 * a * ta * ta
                if x < ta + tc:
                    return s0 + d_acc + vp * (x - ta)
                y = x - ta - tc
                return min(s0 + d_acc + vp * tc + vp * y - 0.5 * a * y * y, s0 + L)
        return self.length

    def time_at(self, s: float) -> float:
        """Seconds from the start until the tool has covered `s` m (bisection on s_at)."""
        lo, hi = 0.0, self.duration
        for _ in range(50):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if self.s_at(mid) < s else (lo, mid)
        return hi

    def pose_at_s(self, s: float) -> np.ndarray:
        j = int(np.clip(np.searchsorted(self.s, s), 1, len(self.s) - 1))
        s0, s1 = self.s[j - 1], self.s[j]
        f = 0.0 if s1 <= s0 else float(np.clip((s - s0) / (s1 - s0), 0.0, 1.0))
        seg, u = (self._segs[j], self._us[j - 1] + f * (self._us[j] - self._us[j - 1])) \
            if self._segs[j] == self._segs[j - 1] else ((self._segs[j - 1], self._us[j - 1]) if f < 0.5
                                                        else (self._segs[j], self._us[j]))
        A, B = self._Ts[seg], self._Ts[seg + 1]
        T = np.eye(4)
        T[:3, :3] = A[:3, :3] @ rotvec_to_matrix(u * matrix_to_rotvec(A[:3, :3].T @ B[:3, :3]))
        T[:3, 3] = self.points[j - 1] + f * (self.points[j] - self.points[j - 1])
        return T

    def pose_at(self, t: float) -> np.ndarray:
        return self._Ts[-1].copy() if t >= self.duration else self.pose_at_s(self.s_at(t))
