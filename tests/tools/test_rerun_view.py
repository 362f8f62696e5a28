"""`cell data view DIR --rerun --save FILE.rrd` and `cell view --rerun --save FILE.rrd`: recordings read back
with Rerun's own reader (rerun.chunk.RrdReader: rerun 0.47 has no rr.dataframe.load_recording)."""

import threading

import numpy as np
import pytest

from cell.cli.main import main as cell_main
from model.synthetic import synthetic_records, write_synthetic_store
from store import Store

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def read_rrd(path):
    """{entity: rows logged on the timelines}, the timelines, and each entity's `poke` timeline values."""
    from rerun.chunk import RrdReader

    counts, timelines, pokes = {}, set(), {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.is_static:
            counts.setdefault(chunk.entity_path, 0)
            continue
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
        timelines |= set(chunk.timeline_names)
        batch = chunk.to_record_batch()
        pokes.setdefault(chunk.entity_path, []).extend(batch.column(batch.schema.names.index("poke")).to_pylist())
    return counts, timelines, {k: sorted(v) for k, v in pokes.items()}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    d = tmp_path_factory.mktemp("pokes") / "store"
    with Store.open(d, cell_id="synthetic") as s:
        write_synthetic_store(s, 12, width=32, height=24, pokes_per_episode=4)
    return d


def test_a_store_replays_to_the_same_recording_as_its_export(store, tmp_path, capsys):
    with Store.open(store, readonly=True) as s:
        rows = s.rows()
    ids = [r["id"] for r in rows]
    assert cell_main(["data", "view", str(store), "--rerun", "--save", str(tmp_path / "store.rrd")]) == 0
    assert "12 pokes logged" in capsys.readouterr().out
    counts, timelines, pokes = read_rrd(tmp_path / "store.rrd")
    assert {"poke", "time", "episode"} <= timelines
    for entity in ("/camera/rgb", "/camera/depth", "/poke/y", "/poke/z_cam", "/poke/outcome", "/status/success_rate",
                   "/world/tooltip"):
        assert counts[entity] == len(rows) and pokes[entity] == ids, entity
    assert counts["/camera/rgb/g"] == sum(r["g_u"] is not None for r in rows)
    assert "/world/camera" in counts and "/model/depth" not in counts  # no model asked for
    export = tmp_path / "ex"
    assert cell_main(["data", "export", str(store), "--out", str(export)]) == 0
    assert cell_main(["data", "view", str(export), "--rerun", "--save", str(tmp_path / "export.rrd")]) == 0
    assert read_rrd(tmp_path / "export.rrd") == (counts, timelines, pokes)
    assert cell_main(["data", "view", str(tmp_path / "nothing"), "--rerun", "--save", str(tmp_path / "x.rrd")]) == 2


def test_the_replay_logs_the_models_outputs(store, tmp_path):
    from model.config import TrainConfig
    from model.train import train

    train(store, TrainConfig(image_size=32, epochs=1, batch_size=8, min_train=4, num_workers=0, device="cpu"),
          tmp_path / "m", registry=False, progress=False)
    assert cell_main(["data", "view", str(store), "--rerun", "--save", str(tmp_path / "m.rrd"),
                      "--model", str(tmp_path / "m")]) == 0
    counts, _, _ = read_rrd(tmp_path / "m.rrd")
    assert counts["/model/depth"] == counts["/model/sigma"] == 12


def test_cell_view_follows_records_as_they_land(store, tmp_path):
    """The live view reads the store read-only while its writer appends: it logs what was there, then each new
    record, and stops after --max-pokes."""
    import shutil

    from cell.control import ControlServer

    live = tmp_path / "live"
    shutil.copytree(store, live)
    states = iter(["running", "running", "paused"])  # what the daemon's status says, request by request
    server = ControlServer(live, lambda req: {"ok": True, "state": next(states, "paused"), "episode": 3}).start()
    rrd = tmp_path / "live.rrd"
    result = {}
    viewer = threading.Thread(target=lambda: result.setdefault("rc", cell_main(
        ["view", "--data", str(live), "--rerun", "--save", str(rrd), "--poll", "0.05", "--max-pokes", "15"])))
    viewer.start()
    with Store.open(live, cell_id="synthetic") as s:  # the cell's writer, meanwhile
        for meta, rgb, depth, gt, seg in synthetic_records(3, width=32, height=24, seed=4, pokes_per_episode=4):
            s.append({**meta, "episode": 3}, rgb, depth, gt_depth=gt, gt_seg=seg)
    viewer.join(timeout=120)
    server.close()
    assert not viewer.is_alive() and result["rc"] == 0
    counts, _, pokes = read_rrd(rrd)
    assert counts["/camera/rgb"] == 15 and pokes["/camera/rgb"] == list(range(1, 16))
    assert np.diff(pokes["/status/picks"]).min() == 1
    assert 1 <= counts["/status/state"] <= 2  # logged when the state changes, not on every look
