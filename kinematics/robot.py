"""Robot models on Pinocchio: built-in UR arms from their DH tables (+ the robot's own
calibration), or any URDF. FK returns T_base_tool, the tooltip in the robot base frame.

Built-in models: `base` is the UR controller's base frame (what it reports TCP poses in,
ROS `base_link` turned 180 degrees about z), the flange frame is `tool0` (DH frame 6) and
the tooltip frame `tooltip` is tool0 composed with `tool_offset`. For a URDF, `base` is the
URDF root and the flange is its last frame named `tool0`, else the last joint's frame.
"""
from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import pinocchio as pin

from .dh import UR_DH, UR_LOWER, UR_UPPER, DHParams
from .transforms import as_transform, rot_x, rot_z

JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


class IKError(RuntimeError):
    """Inverse kinematics did not reach the target; `residual` is the final SE3 log error norm."""

    def __init__(self, message: str, residual: float, q: np.ndarray):
        super().__init__(message)
        self.residual = residual
        self.q = q


def _se3(T: np.ndarray) -> pin.SE3:
    T = np.asarray(T, dtype=float)
    return pin.SE3(T[:3, :3].copy(), T[:3, 3].copy())


def _dh_placement(d: float, a: float, alpha: float) -> np.ndarray:
    """Tz(d) Tx(a) Rx(alpha): the constant part of a standard DH link."""
    T = np.eye(4)
    T[:3, :3] = rot_x(alpha)
    T[0, 3] = a
    T[2, 3] = d
    return T


def _rz4(theta: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot_z(theta)
    return T


def build_dh_model(dh: DHParams, name: str = "arm") -> tuple[pin.Model, int]:
    """A Pinocchio model with one revolute-z joint per DH row; returns (model, tool0 frame id).

    Link i is Rz(theta_i + q_i) Tz(d_i) Tx(a_i) Rx(alpha_i). Pinocchio applies a joint's
    placement *before* its own rotation, so joint i is placed by the constant part of link
    i-1 followed by Rz(theta_i) (rotations about one axis commute, so Rz(theta+q) =
    Rz(theta) Rz(q)); the constant part of link 6 places the flange frame tool0.
    """
    model = pin.Model()
    model.name = name
    parent = 0
    prev = np.eye(4)
    inf = np.full(1, np.inf)
    for i in range(6):
        placement = prev @ _rz4(dh.theta[i])
        parent = model.addJoint(
            parent,
            pin.JointModelRZ(),
            _se3(placement),
            JOINT_NAMES[i],
            inf,
            inf,
            np.array([UR_LOWER[i]]),
            np.array([UR_UPPER[i]]),
        )
        model.addJointFrame(parent)
        prev = _dh_placement(dh.d[i], dh.a[i], dh.alpha[i])
    frame = pin.Frame("tool0", parent, model.getFrameId(JOINT_NAMES[5]), _se3(prev), pin.FrameType.OP_FRAME)
    return model, model.addFrame(frame, False)


def _urdf_flange_frame(model: pin.Model) -> int:
    ids = [i for i, f in enumerate(model.frames) if f.name == "tool0"]
    if ids:
        return ids[-1]
    return model.getFrameId(model.names[model.njoints - 1], pin.FrameType.JOINT)


class RobotModel:
    """A serial arm: FK, Jacobian and IK of its tooltip frame in its base frame.

    Joint vectors are plain angles (radians) in model order; only revolute/prismatic joints
    (nq == nv) are supported, so a URDF with `continuous` joints is refused. One instance
    reuses one pinocchio.Data: share it across threads only behind a lock (or load one
    model per thread). Built-in models carry no inertias: kinematics only.
    """

    def __init__(
        self,
        name: str,
        model: pin.Model,
        flange_frame_id: int,
        tool_offset=None,
        dh: DHParams | None = None,
    ):
        if model.nq != model.nv:
            raise ValueError(f"{name}: joints with nq != nv (continuous, spherical, ...) are not supported")
        self.name = name
        self.dh = dh  # the calibrated DH table the model was built from (None for URDFs)
        self.T_flange_tool = as_transform(tool_offset)
        flange = model.frames[flange_frame_id]
        # Pinocchio's addFrame returns an existing frame of the same name instead of adding
        # ours, so pick a name the URDF does not use.
        tool_name = "tooltip"
        while model.existFrame(tool_name):
            tool_name += "_"
        tool = pin.Frame(
            tool_name,
            flange.parentJoint,
            flange_frame_id,
            flange.placement * _se3(self.T_flange_tool),
            pin.FrameType.OP_FRAME,
        )
        self.flange_frame_id = flange_frame_id
        self.tool_frame_id = model.addFrame(tool, False)
        self.model = model
        self.data = model.createData()
        self.nq = model.nq
        self.lower = np.array(model.lowerPositionLimit, dtype=float)
        self.upper = np.array(model.upperPositionLimit, dtype=float)

    def __repr__(self) -> str:
        return f"RobotModel({self.name!r}, nq={self.nq})"

    def _q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.nq,):
            raise ValueError(f"{self.name}: q must have shape ({self.nq},), got {q.shape}")
        return q

    # Hot path: one forwardKinematics + one frame update on the model's own Data; no
    # other allocation than the returned 4x4 (a fresh array, so callers may keep it).
    def fk(self, q) -> np.ndarray:
        """T_base_tool (4x4) at joint angles q."""
        pin.forwardKinematics(self.model, self.data, self._q(q))
        return pin.updateFramePlacement(self.model, self.data, self.tool_frame_id).homogeneous

    def fk_frame(self, q, frame: str) -> np.ndarray:
        """T_base_frame (4x4) of any named model frame, e.g. 'tool0' (the flange)."""
        pin.forwardKinematics(self.model, self.data, self._q(q))
        return pin.updateFramePlacement(self.model, self.data, self.model.getFrameId(frame)).homogeneous

    def tooltip_position(self, q) -> np.ndarray:
        pin.forwardKinematics(self.model, self.data, self._q(q))
        return pin.updateFramePlacement(self.model, self.data, self.tool_frame_id).translation.copy()

    def tooltip_z(self, q) -> float:
        """Tooltip height above the base's xy plane (metres): the `z` label of a poke."""
        pin.forwardKinematics(self.model, self.data, self._q(q))
        return float(pin.updateFramePlacement(self.model, self.data, self.tool_frame_id).translation[2])

    def jacobian(self, q) -> np.ndarray:
        """6 x nq tooltip Jacobian, [linear; angular] velocity of the tooltip in base axes."""
        return pin.computeFrameJacobian(
            self.model, self.data, self._q(q), self.tool_frame_id, pin.LOCAL_WORLD_ALIGNED
        )

    def within_limits(self, q, margin: float = 0.0) -> bool:
        q = self._q(q)
        return bool(np.all(q >= self.lower + margin) and np.all(q <= self.upper - margin))

    def ik(self, T_target, q_seed, tol: float = 1e-6, max_iter: int = 200, damping: float = 1e-6) -> np.ndarray:
        """Joint angles putting the tooltip at T_target (4x4, base frame), from q_seed.

        Damped least squares on the SE3 log of the tooltip-to-target error, with Pinocchio's
        local frame Jacobian mapped through Jlog6 (so each step is a Newton step on the log
        itself and converges quadratically near the solution). Steps are clipped to 0.5 rad
        per joint to stay in the seed's basin, and q is kept inside the joint limits. Converged
        when both the translation error (m) and the rotation error (rad) are below tol.
        """
        oMdes = _se3(T_target)
        q = np.clip(self._q(q_seed).copy(), self.lower, self.upper)
        model, data, fid = self.model, self.data, self.tool_frame_id
        eye6 = np.eye(6)
        err_norm = np.inf
        for _ in range(max_iter):
            pin.forwardKinematics(model, data, q)
            iMd = pin.updateFramePlacement(model, data, fid).actInv(oMdes)
            err = pin.log6(iMd).vector  # target seen from the tooltip, local frame
            err_norm = float(np.linalg.norm(err))
            if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < tol:
                return q
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
            J = -pin.Jlog6(iMd.inverse()) @ J  # d err / d q
            lam = damping + 1e-3 * min(err_norm, 1.0) ** 2  # more damping far away / near singularities
            dq = -J.T @ np.linalg.solve(J @ J.T + lam * eye6, err)
            # Active set: a joint sitting on a limit and pushed outwards is frozen and the
            # step re-solved, so the other joints make up for it instead of stalling.
            blocked = ((q <= self.lower) & (dq < 0)) | ((q >= self.upper) & (dq > 0))
            if blocked.any():
                J[:, blocked] = 0.0
                dq = -J.T @ np.linalg.solve(J @ J.T + lam * eye6, err)
            step = np.max(np.abs(dq))
            if step > 0.5:
                dq *= 0.5 / step
            q = np.clip(q + dq, self.lower, self.upper)
        raise IKError(
            f"{self.name}: IK did not converge in {max_iter} iterations, residual |log6| = {err_norm:.3e}",
            residual=err_norm,
            q=q,
        )

    def ik_position(self, p_target, q_seed, tol: float = 1e-5, max_iter: int = 300) -> np.ndarray:
        """Joint angles putting the tooltip at `p_target` (base frame, m) in any orientation, from q_seed (the
        reach test of a point: damped least squares on the position error alone, inside the joint limits)."""
        target = np.asarray(p_target, float)
        q = np.clip(self._q(q_seed).copy(), self.lower, self.upper)
        err = np.inf
        for _ in range(max_iter):
            e = target - self.tooltip_position(q)
            err = float(np.linalg.norm(e))
            if err < tol:
                return q
            J = self.jacobian(q)[:3]
            dq = J.T @ np.linalg.solve(J @ J.T + (1e-6 + 1e-3 * min(err, 1.0) ** 2) * np.eye(3), e)
            step = np.max(np.abs(dq))
            if step > 0.5:
                dq *= 0.5 / step
            q = np.clip(q + dq, self.lower, self.upper)
        raise IKError(f"{self.name}: position IK did not converge in {max_iter} iterations, residual {err:.3e} m",
                      residual=err, q=q)


def read_ur_calibration(path: str | Path) -> dict[str, list[float]]:
    """Parse a UR controller's calibration.conf: the four DH delta lists of [mounting].

    The file is INI-like (`delta_theta = [ 1e-05, ... ]`), but a list may wrap over lines and
    other sections hold keys configparser rejects, so it is read by hand.
    """
    text = Path(path).read_text()
    section, buf, key = None, "", None
    found: dict[str, list[float]] = {}
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if key is not None:  # continuation of a wrapped list
            buf += " " + line
        elif m := re.fullmatch(r"\[([^\]]+)\]", line):
            section = m.group(1).strip().lower()
            continue
        elif section == "mounting" and (m := re.match(r"(delta_\w+)\s*[=:]\s*(.*)$", line)):
            key, buf = m.group(1), m.group(2)
        else:
            continue
        if "]" in buf:
            if key in ("delta_theta", "delta_a", "delta_d", "delta_alpha"):
                nums = re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", buf)
                if len(nums) != 6:
                    raise ValueError(f"{path}: {key} has {len(nums)} values, expected 6")
                found[key] = [float(v) for v in nums]
            key = None
    if not found:
        raise ValueError(f"{path}: no [mounting] delta_* lists found")
    for k in ("delta_theta", "delta_a", "delta_d", "delta_alpha"):
        found.setdefault(k, [0.0] * 6)
    return found


def calibration_deltas(model: str, theta, a, d, alpha) -> dict[str, list[float]]:
    """The calibration.conf deltas of a controller that reports these DH parameters (its primary
    interface's KINEMATICS_INFO: nominal + deltas) for the built-in `model`."""
    nominal = UR_DH[model.lower()]
    return {"delta_theta": [float(x - n) for x, n in zip(theta, nominal.theta, strict=True)],
            "delta_a": [float(x - n) for x, n in zip(a, nominal.a, strict=True)],
            "delta_d": [float(x - n) for x, n in zip(d, nominal.d, strict=True)],
            "delta_alpha": [float(x - n) for x, n in zip(alpha, nominal.alpha, strict=True)]}


def format_ur_calibration(deltas: Mapping[str, Sequence[float]], comment: str = "") -> str:
    """A calibration.conf that `read_ur_calibration` (and a UR controller) reads back: [mounting] with
    the four delta lists, at full double precision."""
    lines = [f"# {line}" for line in comment.splitlines()] + ["[mounting]"]
    for key in ("delta_theta", "delta_a", "delta_d", "delta_alpha"):
        lines.append(f"{key} = [ " + ", ".join(repr(float(v)) for v in deltas[key]) + " ]")
    return "\n".join(lines) + "\n"


def load_robot(
    name_or_path: str | Path,
    tool_offset=None,
    calibration: Mapping[str, Sequence[float]] | str | Path | None = None,
) -> RobotModel:
    """A built-in UR model ('ur5e', 'ur10e', 'ur5') or a URDF file path.

    tool_offset: None, T_flange_tool as 4x4, or UR TCP [x, y, z, rx, ry, rz] (flange frame,
    metres, rotation vector). calibration (built-ins only): the dict `read_ur_calibration`
    returns, or a path to calibration.conf; its deltas add to the nominal DH parameters.
    """
    key = str(name_or_path).lower()
    if key in UR_DH:
        if isinstance(calibration, (str, Path)):
            calibration = read_ur_calibration(calibration)
        dh = UR_DH[key].with_calibration(calibration)
        model, flange = build_dh_model(dh, key)
        return RobotModel(key, model, flange, tool_offset, dh)
    path = Path(name_or_path)
    if path.suffix.lower() != ".urdf" or not path.is_file():
        raise ValueError(f"unknown robot {name_or_path!r}: expected one of {sorted(UR_DH)} or a URDF file")
    if calibration:
        raise ValueError("calibration deltas apply to the built-in DH models only, not to a URDF")
    model = pin.buildModelFromUrdf(str(path))
    return RobotModel(model.name or path.stem, model, _urdf_flange_frame(model), tool_offset)


class RobotSpec(Protocol):
    """What `build_robot` reads: a cell config's `robot:` section (cell.config.RobotSection)."""

    model: str
    tool_offset: Sequence[float]
    calibration: str | Path | None


def robot_calibration(robot: RobotSpec) -> dict[str, list[float]] | None:
    """The DH deltas of the calibration.conf that `robot.calibration` names (`~` expanded), or None."""
    if not robot.calibration:
        return None
    return read_ur_calibration(Path(robot.calibration).expanduser())


def build_robot(robot: RobotSpec) -> RobotModel:
    """The robot model a config's `robot:` section describes: a built-in UR model or a URDF (`model`), the
    tool's TCP (`tool_offset`), and the controller's own calibration deltas (`calibration`). The one place
    a section becomes a model, for the loop, the safety checks, the sim and replay drivers and the tools."""
    return load_robot(robot.model, tool_offset=list(robot.tool_offset), calibration=robot_calibration(robot))
