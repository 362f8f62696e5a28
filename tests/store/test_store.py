import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from conftest import META, frame
from store import Store, StoreError, split_for_episode


def test_roundtrip_is_lossless(tmp_path):
    rgb, depth = frame()
    with Store.open(tmp_path, cell_id="c1") as s:
        uid = s.append(dict(META, episode=3, q=np.arange(6.0)), rgb, depth, gt_depth=depth + 1)
    with Store.open(tmp_path, readonly=True) as s:
        (rec,) = list(s.records())
        arr = rec.arrays()
    assert rec.uid == uid and rec.episode == 3 and rec.cell_id == "c1" and rec.g == (1.5, 2.5)
    assert rec.q == list(np.arange(6.0)) and np.allclose(rec.T_base_cam, np.eye(4))
    assert np.array_equal(arr["rgb"], rgb)
    assert np.array_equal(arr["depth"], depth, equal_nan=True) and arr["depth"].dtype == np.float32
    assert np.isnan(arr["gt_depth"][0, 0])


def test_split_is_by_whole_episode_one_in_ten(tmp_path):
    rgb, depth = frame()
    with Store.open(tmp_path, cell_id="c") as s:
        for ep in range(30):
            for _ in range(2):
                s.append(dict(META, episode=ep), rgb, depth)
        test = list(s.records("test"))
        train = list(s.records("train"))
    assert {r.episode for r in test} == {9, 19, 29}
    assert not ({r.episode for r in test} & {r.episode for r in train})
    assert len(test) == 6 and len(train) == 54
    assert split_for_episode(19) == "test" and split_for_episode(20) == "train"


def test_verify_names_each_missing_or_tampered_file(tmp_path):
    rgb, depth = frame()
    with Store.open(tmp_path, cell_id="c") as s:
        uids = [s.append(dict(META, episode=0), rgb, depth) for _ in range(3)]
        recs = list(s.records())
        assert s.verify() == []
    (tmp_path / recs[0].frame_file).unlink()
    with open(tmp_path / recs[1].frame_file, "r+b") as f:
        f.seek(200)
        f.write(b"\xff\xff")
    with Store.open(tmp_path, readonly=True) as s:
        problems = s.verify()
    assert len(problems) == 2
    assert uids[0] in problems[0] and "missing" in problems[0]
    assert uids[1] in problems[1] and "hash" in problems[1]


def test_bad_meta_is_named(tmp_path):
    rgb, depth = frame()
    with Store.open(tmp_path / "s", cell_id="c") as s:
        with pytest.raises(StoreError, match="missing \\['episode'\\]"):
            s.append({k: v for k, v in META.items()}, rgb, depth)
        with pytest.raises(StoreError, match="unknown \\['colour'\\]"):
            s.append(dict(META, episode=0, colour=1), rgb, depth)


def test_a_folder_that_is_not_a_store_is_named(tmp_path):
    with pytest.raises(StoreError, match="not a dataset store"):
        Store.open(tmp_path / "empty", readonly=True)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "store.sqlite").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="damaged or not a store"):
        Store.open(junk)


WRITER = textwrap.dedent("""
    import sys, numpy as np
    from store import Store
    s = Store.open(sys.argv[1], cell_id="k")
    rgb = np.zeros((64, 64, 3), np.uint8); depth = np.ones((64, 64), np.float32)
    meta = dict(bin="A", intrinsics={}, T_base_cam=np.eye(4).tolist(), y=0, reason="force")
    print("ready", flush=True)
    i = 0
    while True:
        s.append(dict(meta, episode=i // 7), rgb + (i % 255), depth * i); i += 1
""")


def test_kill_9_mid_write_leaves_every_record_complete(tmp_path):
    """SIGKILL a writer at random moments, many times: after each, the store opens, verifies and appends."""
    rng = np.random.default_rng(1)
    counts = []
    for _ in range(8):
        p = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE)
        assert p.stdout.readline().strip() == b"ready"
        time.sleep(rng.uniform(0.02, 0.3))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        with Store.open(tmp_path, cell_id="k") as s:  # a writer's open sweeps orphan frame files
            assert s.verify() == []
            counts.append(len(s))
            files = list((tmp_path / "frames").rglob("*.npz"))
            assert len(files) == len(s)
            for rec in s.records():
                a = rec.arrays()
                assert a["rgb"].shape == (64, 64, 3)
    assert counts == sorted(counts) and counts[-1] > counts[0] > 0
