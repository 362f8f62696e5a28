"""A RealSense recording cut short at its tail is reported as damaged, never as a normal end (issue 10,
item 14). librealsense 2.59 plays a .db3 whose last bytes are cut off without complaint: depending on the
cut it plays every frame, stops early at what looks like the end, or fails to open ("malformed")."""

from __future__ import annotations

from pathlib import Path

import pytest

rs = pytest.importorskip("pyrealsense2")

import drivers.base as base  # noqa: E402
import drivers.recording_check as rsd  # noqa: E402  (the recording file check's home)
from drivers.base import EndOfRecording, RecordingError  # noqa: E402
from drivers.realsense import RealSenseCamera  # noqa: E402
from test_realsense import N_FRAMES, make_recording  # noqa: E402

# Looked up when used, so that each test fails on its own where they are missing.
RecordingDamaged = getattr(base, "RecordingDamaged", type("RecordingDamagedMissing", (Exception,), {}))


def check_recording_file(path: Path) -> None:
    rsd.check_recording_file(path)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return make_recording(tmp_path_factory.mktemp("rs_trunc") / "scene.db3")


def play(path: Path, loop: bool = False) -> list[int]:
    numbers = []
    with RealSenseCamera(recording=path, loop=loop) as cam:
        for _ in range(3 * N_FRAMES):
            numbers.append(cam.read(timeout=1.0).frame_number)
    return numbers


def test_a_complete_recording_ends_normally(recording):
    with pytest.raises(EndOfRecording, match="end of recording after 5 frames") as err:
        play(recording)
    assert not isinstance(err.value, RecordingDamaged)


# 1 and 100 bytes: librealsense 2.59 opens the file and plays all 5 or only 3 frames, then "ends";
# 1000 bytes and more: it fails to open the file ("database disk image is malformed").
@pytest.mark.parametrize("cut", [1, 100, 1000, 4096, 10000])
def test_a_recording_cut_at_its_tail_is_damaged(recording, tmp_path, cut):
    check_recording_file(recording)  # the whole file passes
    data = recording.read_bytes()
    path = tmp_path / "cut.db3"
    path.write_bytes(data[:-cut])
    with pytest.raises(RecordingDamaged, match="truncated") as err:
        play(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: ") and "damaged" in msg and "\n" not in msg
    with pytest.raises(RecordingDamaged):  # looping does not hide it either
        play(path, loop=True)


def test_frames_lost_at_the_tail_are_damage_not_the_end(recording, tmp_path):
    """Same size, the last bytes zeroed: the file looks whole, librealsense plays 3 of 5 pairs and stops."""
    data = bytearray(recording.read_bytes())
    data[-100:] = bytes(100)
    path = tmp_path / "zeroed.db3"
    path.write_bytes(bytes(data))
    check_recording_file(path)  # nothing to see in the file's structure
    stopped = r"damaged recording: playback stopped after [0-4] of 5 (depth|colour) frames"
    with pytest.raises(RecordingDamaged, match=stopped) as err:
        play(path)
    assert str(err.value).startswith(f"{path}: ")


def test_garbage_is_still_not_a_recording(tmp_path):
    path = tmp_path / "noise.db3"
    path.write_bytes(b"\x00not sqlite" * 500)
    with pytest.raises(RecordingError, match="cannot be played") as err:
        RealSenseCamera(recording=path).connect()
    assert not isinstance(err.value, RecordingDamaged)


# ------------------------------------------------------------------------- ROS 1 .bag (librealsense < 2.59)
def _fields(fields: dict[str, bytes]) -> bytes:
    return b"".join(len(k.encode() + b"=" + v).to_bytes(4, "little") + k.encode() + b"=" + v
                    for k, v in fields.items())


def _record(fields: dict[str, bytes], data: bytes) -> bytes:
    header = _fields(fields)
    return len(header).to_bytes(4, "little") + header + len(data).to_bytes(4, "little") + data


def make_bag(path: Path, index_pos_override: int | None = None) -> Path:
    """A minimal closed ROS 1 bag (format 2.0): header, one chunk, then the index (1 connection, 1 chunk
    info) at the tail, as rosbag writes it."""
    u32, u64 = (lambda n: n.to_bytes(4, "little")), (lambda n: n.to_bytes(8, "little"))
    conn = _record({"op": b"\x07", "conn": u32(0), "topic": b"/device_0/info"},
                   _fields({"topic": b"/device_0/info", "type": b"diagnostic_msgs/KeyValue"}))
    msg = _record({"op": b"\x02", "conn": u32(0), "time": u64(1)}, b"hello")
    chunk = _record({"op": b"\x05", "compression": b"none", "size": u32(len(conn) + len(msg))}, conn + msg)
    magic = b"#ROSBAG V2.0\n"
    head_len = len(_record({"op": b"\x03", "index_pos": u64(0), "conn_count": u32(1), "chunk_count": u32(1)},
                           b""))
    start = len(magic) + 4096
    index_pos = start + len(chunk)
    fields = {"op": b"\x03", "index_pos": u64(index_pos if index_pos_override is None else index_pos_override),
              "conn_count": u32(1), "chunk_count": u32(1)}
    header = _record(fields, b" " * (4096 - head_len))
    info = _record({"op": b"\x06", "ver": u32(1), "chunk_pos": u64(start), "start_time": u64(1),
                    "end_time": u64(1), "count": u32(1)}, u32(0) + u32(1))
    path.write_bytes(magic + header + chunk + conn + info)
    return path


def test_bag_index_checks(tmp_path):
    bag = make_bag(tmp_path / "whole.bag")
    check_recording_file(bag)
    data = bag.read_bytes()
    for cut in (1, 30, 200, len(data) - 4200):
        cut_bag = tmp_path / f"cut{cut}.bag"
        cut_bag.write_bytes(data[:-cut])
        with pytest.raises(RecordingDamaged, match=f"^{cut_bag}: damaged recording: truncated"):
            check_recording_file(cut_bag)
    with pytest.raises(RecordingDamaged, match="no index"):
        check_recording_file(make_bag(tmp_path / "open.bag", index_pos_override=0))
