"""Replay drivers: a dataset store (docs/store.md) played back so the whole loop runs on a recording.

`ReplayCamera` returns the stored frames in record order; `ReplayArm` and `ReplayGripper` return the
stored contact results (joint angles, stop reason, force, vacuum) of the same records. With the original
config (same policy seed) the loop commands the same pokes and rebuilds the same labels from the replayed
joint angles. Motions are instantaneous no-ops.

Camera and arm built from one config play one shared tape, so they cannot drift apart: the camera moves
it on (one record per `read()`), and each `descend_until_contact` replays the contact of the record whose
frame the camera read last, once. A frame that fails to load, or that the loop never pokes (a bin swap),
is passed over with its contact; a descent with no fresh frame is refused as out of step. An arm with a
tape of its own (no replay camera on it) moves it on itself, one record per descent.

The store is read through `store`'s reader (read-only, docs/store.md): sim_drivers do not depend on
`cell`. Every frame file is checked against its SHA-256 before it is used. At the end
each driver raises `EndOfRecording`, or starts again from the first record with `camera.loop`.
All three take their store from `camera.recording` (one directory holds images and contacts).
"""

from __future__ import annotations

import sqlite3
import threading
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import (
    Arm,
    Camera,
    ContactResult,
    DriverError,
    EndOfRecording,
    Frame,
    Gripper,
    RecordingError,
    StopReason,
)
from kinematics.camera import Intrinsics
from kinematics.robot import IKError
from sim_drivers.config import ReplayArmSection, ReplayCameraSection, ReplayGripperSection
from store import DB_NAME, FrameMismatch, FrameMissing, StoreError, StoreReader, read_frame

# A recorded stop this little below a descent's end is the stop that descent makes: the recording's arm
# stopped at its own travel limit or on the floor (with the cup compressed to that same limit), and the
# joint angles it reported carry encoder noise (the sim's 1e-5 rad moves the tooltip ~10 um) and the IK's
# residual. Without it, 15 of 80 floor contacts replayed as travel limits. Far below any bin's geometry.
REACH_TOLERANCE_M = 5e-4


class StoreTape:
    """The records of one store in id order, like a tape: `next()` gives the following one."""

    def __init__(self, root: str | Path, loop: bool = False):
        self.root, self.loop = Path(root), loop
        self._reader: StoreReader | None = None
        self._last_id = 0
        self.played = 0
        self._users: set[int] = set()  # the drivers that have it open (one tape may serve camera and arm)
        self.camera_drives = False  # a replay camera reads this tape: it moves it on, the arm follows
        self.frame_record: dict[str, Any] | None = None  # the record of the frame read last, until poked
        self.gripper: ReplayGripper | None = None  # the replay gripper on this tape, told of every contact

    def open(self, user: object | None = None) -> None:
        self._users.add(id(user))
        if self._reader is not None:
            return
        if not self.root.is_dir():
            raise RecordingError(f"{self.root}: no such store directory")
        try:
            reader = StoreReader.open(self.root)  # refuses a format it does not read
        except StoreError as exc:
            raise RecordingError(str(exc)) from None
        try:
            count = len(reader)
        except sqlite3.DatabaseError as exc:
            reader.close()
            raise RecordingError(f"{self.root / DB_NAME}: damaged or not a store database ({exc})") from None
        if count == 0:
            reader.close()
            raise RecordingError(f"{self.root}: the store has no records to replay")
        self._reader, self._last_id = reader, 0

    def close(self, user: object | None = None) -> None:
        """Closes the tape once its last user has closed it (the position is kept until then)."""
        self._users.discard(id(user))
        if self._users:
            return
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        self.frame_record = None

    def first(self) -> dict[str, Any]:
        """The first record's cell and intrinsics, without moving the tape."""
        (row,) = self._reader.rows(("cell_id", "intrinsics"), limit=1)
        return row

    def next(self) -> dict[str, Any]:
        if self._reader is None:
            raise DriverError(f"replay of {self.root}: connect() first")
        record = self._reader.next_record(self._last_id)
        if record is None and self.loop and self._last_id:
            self._last_id = 0
            return self.next()
        if record is None:
            raise EndOfRecording(f"{self.root}: end of recording after {self.played} records")
        rec = record.row
        self._last_id = rec["id"]
        self.played += 1
        return rec

    def arrays(self, rec: dict[str, Any]) -> dict[str, np.ndarray]:
        """The record's images, after checking the frame file against its hash."""
        where = f"{self.root}: record {rec['id']} ({rec['uid']}): frame file {rec['frame_file']}"
        try:
            return read_frame(self.root, rec["frame_file"], rec["frame_sha256"])
        except FrameMissing:
            raise RecordingError(f"{where} is missing") from None
        except FrameMismatch:
            raise RecordingError(f"{where} does not match its hash (damaged)") from None


def _store_dir(camera) -> Path:
    """The store of a config's camera section (`camera.recording`), which all three drivers replay."""
    recording = getattr(camera, "recording", None)
    if recording is None:
        raise RecordingError("replay drivers read the store named by camera.recording, which is not set")
    return Path(recording)


# id(camera section) -> (a weak reference to that section, its tape): the replay camera and arm built
# from one config (cell.hardware hands each its own section, and both the camera section naming the
# store) find the same tape here.
_SHARED: dict[int, tuple[weakref.ref, StoreTape]] = {}
_SHARED_LOCK = threading.Lock()


def shared_tape(camera) -> StoreTape:
    """The one tape of the store `camera.recording` names that every replay driver built with this camera
    section object plays."""
    root = _store_dir(camera)
    with _SHARED_LOCK:
        for key in [k for k, (ref, _) in _SHARED.items() if ref() is None]:
            del _SHARED[key]
        entry = _SHARED.get(id(camera))
        if entry is None or entry[0]() is not camera:
            entry = (weakref.ref(camera), StoreTape(root, getattr(camera, "loop", False)))
            _SHARED[id(camera)] = entry
        return entry[1]


class ReplayCamera(Camera):
    def __init__(self, store: str | Path, loop: bool = False, tape: StoreTape | None = None):
        self.tape = tape if tape is not None else StoreTape(store, loop)
        self.tape.camera_drives = True
        self.serial = ""
        self._intrinsics: Intrinsics | None = None
        self.T_base_cam: np.ndarray | None = None  # as recorded with the current frame

    @classmethod
    def from_config(cls, camera: ReplayCameraSection) -> ReplayCamera:
        return cls(_store_dir(camera), loop=camera.loop, tape=shared_tape(camera))

    def connect(self) -> None:
        self.tape.open(self)
        first = self.tape.first()
        self.serial = f"replay:{first['cell_id']}"
        self._intrinsics = Intrinsics.from_dict(first["intrinsics"])

    def close(self) -> None:
        self.tape.close(self)

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intrinsics is None:
            raise DriverError("replay camera: connect() first")
        return self._intrinsics

    def clock(self) -> None:
        """None: the frames are recorded, their stamps say when they were taken, not when they are read
        (the loop takes them as they come; they were captured by the recording cell's own rules)."""
        return None

    def read(self, timeout: float | None = None) -> Frame:
        self.tape.frame_record = None  # the previous frame's contact is gone with it, poked or not
        rec = self.tape.next()
        arrays = self.tape.arrays(rec)  # a frame that fails to load takes its contact with it
        self._intrinsics = Intrinsics.from_dict(rec["intrinsics"])
        self.T_base_cam = np.asarray(rec["T_base_cam"], float).reshape(4, 4)
        gt = {"uid": rec["uid"]}
        if "gt_depth" in arrays:
            gt["depth"] = arrays["gt_depth"]
        if "gt_seg" in arrays:
            gt["segmentation"] = arrays["gt_seg"]
        try:
            frame = Frame(arrays["rgb"], arrays["depth"].astype(np.float32, copy=False), self._intrinsics,
                          self.serial, float(rec["time"]), int(rec["id"]), gt)
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"{self.tape.root}: record {rec['id']} ({rec['uid']}): bad frame ({exc})") from None
        self.tape.frame_record = rec  # the arm's next descent replays this record's contact
        return frame


class ReplayGripper(Gripper):
    """Vacuum as recorded: after a contact that `ReplayArm` replayed (the loop hands the gripper to the
    descent), sealed exactly when that attempt succeeded, at its recorded vacuum level."""

    def __init__(self):
        self.on, self.record = False, None

    @classmethod
    def from_config(cls, gripper: ReplayGripperSection, camera) -> ReplayGripper:
        """`camera`: the config's camera section, whose `recording` names the store."""
        g = cls()
        shared_tape(camera).gripper = g  # a descent that does not watch the seal still seals as recorded
        return g

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def contact(self, rec: dict[str, Any]) -> None:
        """Called by `ReplayArm` at each replayed contact."""
        self.record = rec

    def vacuum_on(self) -> None:
        self.on, self.record = True, None

    def vacuum_off(self) -> None:
        self.on, self.record = False, None

    def has_seal(self) -> bool:
        return self.on and self.record is not None and bool(self.record["y"])

    def vacuum_level(self) -> float:
        if not self.on or self.record is None:
            return 0.0
        return float(self.record["vacuum"] or 0.0)


class ReplayArm(Arm):
    """Moves are instantaneous; each descent returns a stored contact (that of the replay camera's last
    frame, or the next one on a tape of its own), its pose from FK of q."""

    def __init__(self, store: str | Path, robot, home_q, loop: bool = False, tape: StoreTape | None = None):
        self.tape = tape if tape is not None else StoreTape(store, loop)
        self._peeked: dict[str, Any] | None = None  # a record read ahead by a descent that ended above it
        self.robot = robot
        self.q = np.asarray(home_q, float)
        self.pose = robot.fk(self.q)

    @classmethod
    def from_config(cls, arm: ReplayArmSection, robot, camera) -> ReplayArm:
        """`robot`: the robot model (FK of the replayed joint angles); `camera`: the config's camera section,
        whose `recording` names the store (a replay camera built from the same section shares the tape)."""
        return cls(_store_dir(camera), robot, arm.home_q, loop=getattr(camera, "loop", False),
                   tape=shared_tape(camera))

    def connect(self) -> None:
        self.tape.open(self)

    def close(self) -> None:
        self.tape.close(self)

    def _next_contact(self) -> dict[str, Any]:
        """The record whose contact this descent replays: that of the camera's last frame (once), or the
        next on the tape when no replay camera shares it."""
        tape = self.tape
        if not tape.camera_drives:
            rec, self._peeked = self._peeked or tape.next(), None
            return rec
        if tape._reader is None:
            raise DriverError(f"replay of {tape.root}: connect() first")
        rec, tape.frame_record = tape.frame_record, None
        if rec is None:
            if tape._last_id == 0:
                why = "no frame has been read yet"
            else:
                why = f"no frame was read after record {tape._last_id}, whose contact is used or lost"
            raise RecordingError(f"{tape.root}: replay arm out of step with the camera: {why}; a descent "
                                 "replays the contact of the frame read just before it, once")
        return rec

    def joint_positions(self) -> np.ndarray:
        return self.q.copy()  # the last commanded or replayed joint angles (moves are not solved by IK)

    def tcp_pose(self) -> np.ndarray:
        return self.pose.copy()

    def move_to(self, pose: np.ndarray, speed: float, acceleration: float) -> None:
        self.pose = np.array(pose, float)

    def move_joints(self, q: np.ndarray, speed: float, acceleration: float) -> None:
        self.q = np.array(q, float)
        self.pose = self.robot.fk(self.q)

    def _ends_above(self, max_travel: float) -> bool:
        """Whether this descent's travel ends above the next recorded contact (the loop descends to a bin's
        rim first without watching the seal): it then stops at its travel limit and leaves the contact for
        the next descent."""
        tape = self.tape
        if tape.camera_drives:
            rec = tape.frame_record
        else:
            self._peeked = rec = self._peeked or tape.next()
        try:
            z = self.robot.fk(np.asarray(rec["q"], float))[2, 3]
        except (TypeError, ValueError, KeyError):
            return False  # no usable contact: the descent says so
        return bool(self.pose[2, 3] - max_travel > z + REACH_TOLERANCE_M)

    def descend_until_contact(self, speed: float, max_travel: float, force_threshold: float,
                              gripper: Gripper | None = None) -> ContactResult:
        if self.tape._reader is not None and (self.tape.frame_record is not None or not self.tape.camera_drives) \
                and self._ends_above(max_travel):
            pose = self.pose.copy()
            pose[2, 3] -= max_travel
            # The joint angles of where the descent ends, not of where it began: a label is FK of q.
            try:
                q = self.robot.ik(pose, self.q)
            except IKError as exc:
                raise RecordingError(f"{self.tape.root}: a descent of {max_travel:.4f} m ends where the arm cannot "
                                     f"reach ({exc})") from None
            self.q, self.pose = q, pose
            return ContactResult(q.copy(), pose.copy(), 0.0, StopReason.TRAVEL_LIMIT, float(max_travel))
        rec = self._next_contact()
        where = f"{self.tape.root}: record {rec['id']} ({rec['uid']})"
        try:
            q = np.asarray(rec["q"], float)
            reason = StopReason(rec["reason"])
            pose = self.robot.fk(q)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: no usable contact (q {rec['q']!r}, reason {rec['reason']!r}: "
                                 f"{exc})") from None
        start_z = self.pose[2, 3]
        self.q, self.pose = q, pose
        if isinstance(gripper, ReplayGripper):
            gripper.contact(rec)
        elif self.tape.gripper is not None:
            self.tape.gripper.contact(rec)
        gt: dict[str, Any] = {"replayed_uid": rec["uid"]}
        surface_z = self._surface_z(rec)
        if surface_z is not None:
            gt["surface_z"] = surface_z
        return ContactResult(q.copy(), pose.copy(), float(rec["force"] or 0.0), reason,
                             max(0.0, float(start_z - pose[2, 3])), float(rec["vacuum"] or 0.0), gt)

    @staticmethod
    def _surface_z(rec: dict[str, Any]) -> float | None:
        """The true surface height under the contact (sim stores), recovered from `gt_z_cam`: the loop
        labels it as the depth of (contact x, y, surface_z), which is affine in surface_z."""
        if rec.get("gt_z_cam") is None or rec.get("contact") is None:
            return None
        T = np.linalg.inv(np.asarray(rec["T_base_cam"], float).reshape(4, 4))
        x, y = rec["contact"][:2]
        slope = T[2, 2]
        if abs(slope) < 1e-9:  # a camera looking sideways: depth does not depend on height
            return None
        return float((rec["gt_z_cam"] - (T[2, 0] * x + T[2, 1] * y + T[2, 3])) / slope)

    def is_protective_stopped(self) -> bool:
        return False

    def recover(self) -> None: ...
