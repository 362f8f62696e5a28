"""Playing a RealSense recording (.db3 or .bag) frame by frame, for `drivers.realsense.RealSenseCamera`.

librealsense 2.59 plays a .db3 with its last bytes missing as if it were whole, so the file's own structure is
checked before it is played (`check_recording_file`), and at its end the frames that arrived are counted against
those the .db3 holds (`Playback.check_played_whole`).
"""

from __future__ import annotations

import contextlib
import re
import sqlite3
import threading
import time
from collections import deque
from pathlib import Path

from drivers.base import RecordingDamaged, RecordingError
from drivers.recording_check import SQLITE_MAGIC, check_recording_file


def compose_frameset(rs, depth, color):
    """One frameset of a depth and a colour frame, the input rs.align and the filters expect."""
    out = rs.frame_queue(1)
    block = rs.processing_block(lambda f, src: src.frame_ready(src.allocate_composite_frame([depth, color])))
    block.start(out)
    block.invoke(depth)
    return out.wait_for_frame(1000).as_frameset()



class Playback:
    """A recording played frame by frame. In non-real-time mode librealsense hands each frame to the
    sensor callback and waits for it to return, so the callback blocks while our small hand-off queue
    is full and no frame is ever dropped. (An rs.pipeline keeps only its newest frameset and drops the
    rest whenever the reader is slower than the file.) Depth and colour are paired by timestamp."""

    HANDOFF = 2  # frames waiting for read(): the playback thread waits beyond this

    def __init__(self, rs, path: Path, fps: int = 30):
        self.rs, self.path = rs, path
        check_recording_file(path)
        self.context = rs.context()
        try:
            self.device = self.context.load_device(str(path))
        except RuntimeError as exc:
            if "malformed" in str(exc):  # a database that SQLite itself finds damaged
                raise RecordingDamaged(f"{path}: damaged recording: it cannot be opened ({exc})") from None
            raise RecordingError(f"{path}: cannot be played: it is damaged or not a RealSense recording "
                                 f"({exc})") from None
        self.playback = self.device.as_playback()
        self.playback.set_real_time(False)
        streams = self._streams()
        (self.depth_profile, dsensor), (self.color_profile, csensor) = streams["depth"], streams["color"]
        self.tolerance_ms = 500.0 / max(1, self.color_profile.fps())
        self._arrived: deque = deque()  # frames from the playback thread, at most HANDOFF once started
        self._cv = threading.Condition()
        self._bounded = False  # until every sensor runs, never block librealsense (resume() waits for it)
        self._pending = {True: deque(), False: deque()}  # is_depth -> frames waiting for a partner
        self._closed = False
        self.arrived = {True: 0, False: 0}  # is_depth -> frames librealsense has played
        self._sensors = [dsensor] if dsensor is csensor else [dsensor, csensor]
        self.playback.pause()  # start every sensor before the first frame is read, or its frames are lost
        if dsensor is csensor:
            dsensor.open([self.depth_profile, self.color_profile])
        else:
            dsensor.open(self.depth_profile)
            csensor.open(self.color_profile)
        for s in self._sensors:
            s.start(self._on_frame)
        self.playback.resume()
        self._bounded = True

    def _streams(self) -> dict:
        rs, found = self.rs, {}
        sensors = list(self.device.query_sensors())
        for index, sensor in enumerate(sensors):
            for p in sensor.get_stream_profiles():
                kind = p.stream_type()
                if kind == rs.stream.depth and p.format() == rs.format.z16:
                    found.setdefault("depth", (p.as_video_stream_profile(), index))
                elif kind == rs.stream.color:
                    found.setdefault("color", (p.as_video_stream_profile(), index))
        missing = [k for k in ("depth", "color") if k not in found]
        if missing:
            raise RecordingError(f"{self.path}: has no {' or '.join(missing)} stream")
        # rosbag topics of the played streams: /device_<d>/sensor_<i>/<Name>_<index>/image/data[/...]
        self._topics = {k == "depth": re.compile(rf"/device_\d+/sensor_{i}/{re.escape(p.stream_name())}_"
                                                  rf"{p.stream_index()}/image/data(/|$)")
                        for k, (p, i) in found.items()}
        # One Python object per sensor, so that "the same sensor" is an identity test.
        return {k: (prof, sensors[i]) for k, (prof, i) in found.items()}

    def _on_frame(self, frame) -> None:  # on librealsense's playback thread
        frame.keep()
        with self._cv:
            self.arrived[frame.is_depth_frame()] += 1
            while self._bounded and len(self._arrived) >= self.HANDOFF and not self._closed:
                self._cv.wait(0.05)
            self._arrived.append(frame)
            self._cv.notify_all()

    def _take(self, timeout: float):
        with self._cv:
            if not self._arrived:
                self._cv.wait(timeout)
            if not self._arrived:
                return None
            frame = self._arrived.popleft()
            self._cv.notify_all()
            return frame

    def _match(self):
        """The oldest depth and colour frames within half a frame period of each other (frames with no
        partner are dropped); clocks that differ by over a second pair in arrival order."""
        depth, color = self._pending[True], self._pending[False]
        while depth and color:
            dt = depth[0].get_timestamp() - color[0].get_timestamp()
            if abs(dt) <= self.tolerance_ms or abs(dt) > 1000.0:
                return depth.popleft(), color.popleft()
            (depth if dt < 0 else color).popleft()
        return None

    def next(self, timeout: float):
        deadline = time.monotonic() + timeout
        while True:
            pair = self._match()
            if pair is not None:
                return self._compose(*pair)
            frame = self._take(max(0.0, min(0.05, deadline - time.monotonic())))
            if frame is None:
                if time.monotonic() >= deadline:
                    return None
                continue
            self._pending[frame.is_depth_frame()].append(frame)

    def _compose(self, depth, color):
        return compose_frameset(self.rs, depth, color)

    def ended(self) -> bool:
        stopped = self.playback.current_status() == self.rs.playback_status.stopped
        with self._cv:  # next() has already paired whatever could be paired
            return stopped and not self._arrived

    def stored_frames(self) -> dict[bool, int] | None:
        """Frames the .db3 holds for the played depth and colour streams (is_depth -> count), read with
        sqlite3 (read-only, immutable); None where that cannot be told (a .bag, unknown topic names).
        Raises `RecordingDamaged` when SQLite finds the database damaged."""
        try:
            with self.path.open("rb") as f:
                if f.read(len(SQLITE_MAGIC)) != SQLITE_MAGIC:
                    return None
            conn = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro&immutable=1", uri=True)
            try:
                rows = conn.execute("SELECT t.name, COUNT(m.id) FROM topics t JOIN messages m ON m.topic_id = t.id"
                                    " WHERE t.name LIKE '%/image/data%' GROUP BY t.id").fetchall()
            finally:
                conn.close()
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot be read ({exc.strerror or exc})") from None
        except sqlite3.DatabaseError as exc:
            raise RecordingDamaged(f"{self.path}: damaged recording: its database cannot be read ({exc})") from None
        counts = {}
        for is_depth, pattern in self._topics.items():
            matches = [n for name, n in rows if pattern.match(name)]
            if len(matches) != 1:
                return None
            counts[is_depth] = matches[0]
        return counts

    def check_played_whole(self) -> None:
        """At the end of playback: `RecordingDamaged` when fewer frames were played than the file holds
        (librealsense stops quietly where it cannot read on)."""
        stored = self.stored_frames()
        if stored is None:
            return
        with self._cv:
            arrived = dict(self.arrived)
        short = [f"{arrived[d]} of {stored[d]} {'depth' if d else 'colour'} frames" for d in (True, False)
                 if arrived[d] < stored[d]]
        if short:
            raise RecordingDamaged(f"{self.path}: damaged recording: playback stopped after {' and '.join(short)} "
                                   "(the file is truncated or damaged)")

    def close(self) -> None:
        with self._cv:
            self._closed = True  # unblocks the playback thread
            self._cv.notify_all()
        for s in self._sensors:
            for step in (s.stop, s.close):
                with contextlib.suppress(RuntimeError):  # already stopped or closed
                    step()
