"""`cell data export`: a store as LeRobot's v3.0 dataset layout or plain Parquet, read back with the real
readers (Hugging Face `datasets`, pyarrow), checked against the store; `cell train` on an export."""

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from cell.cli.main import main as cell_main
from model.export import ExportError, ExportReader, export
from model.export.card import column_meanings
from model.export.features import DEPTH, NOT_EXPORTED, RGB, STORE_ID
from model.synthetic import synthetic_records, write_synthetic_store
from store import COLUMNS, JSON_COLUMNS, Store, read_frame

pytestmark = pytest.mark.usefixtures("torch_one_thread")
W, H = 36, 28


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    d = tmp_path_factory.mktemp("pokes") / "store"
    with Store.open(d, cell_id="synthetic") as s:
        write_synthetic_store(s, 100, width=W, height=H, pokes_per_episode=5)  # 20 episodes, test: 9 and 19
        meta, rgb, depth, *_ = next(synthetic_records(1, width=W, height=H, seed=9))
        s.append({**meta, "uid": "f" * 32, "episode": 20, "g_u": None, "g_v": None, "z": None, "z_cam": None,
                  "contact": None, "gt_z_cam": None, "reason": "travel_limit", "y": 0}, rgb, depth)  # nulls
    return d


@pytest.fixture(scope="module")
def lerobot(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("ex") / "lerobot"
    assert cell_main(["data", "export", str(store), "--out", str(out)]) == 0
    return out


def _store_rows(store):
    with Store.open(store, readonly=True) as s:
        rows = s.rows()
    return rows, [read_frame(store, r["frame_file"]) for r in rows]


def _check_record_columns(got: dict, row: dict):
    assert got[STORE_ID] == row["id"]
    for name in COLUMNS:
        if name in NOT_EXPORTED:
            continue
        value = got[name]
        if name in JSON_COLUMNS and isinstance(value, str):
            value = json.loads(value)
        if row[name] is None:
            assert value is None, name
        elif isinstance(row[name], float):
            assert value == row[name] and isinstance(value, float), name  # float64: bit for bit
        else:
            assert np.array_equal(np.ravel(value), np.ravel(row[name])), name  # T_base_cam: 16, row-major


def test_lerobot_export_loads_with_datasets_every_feature_as_in_the_store(store, lerobot, tmp_path):
    import datasets

    files = sorted(str(p) for p in lerobot.glob("data/chunk-*/file-*.parquet"))
    assert [Path(f).relative_to(lerobot).as_posix() for f in files] == ["data/chunk-000/file-000.parquet"]
    ds = datasets.load_dataset("parquet", data_files=files, split="train", cache_dir=str(tmp_path / "hf"))
    rows, frames = _store_rows(store)
    assert len(ds) == len(rows) == 101
    assert isinstance(ds.features[RGB], datasets.Image) and isinstance(ds.features[DEPTH], datasets.Image)
    episodes = {}
    for i, (got, row, fr) in enumerate(zip(ds, rows, frames)):
        rgb, depth = np.array(got[RGB]), np.array(got[DEPTH])
        assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3) and np.array_equal(rgb, fr["rgb"])
        assert depth.dtype == np.float32 and depth.shape == (H, W)
        assert np.array_equal(depth, fr["depth"], equal_nan=True) and np.isnan(depth).any()  # lossless, holes kept
        _check_record_columns(got, row)
        assert len(got["T_base_cam"]) == 16 and len(got["q"]) == 6 and len(got["contact"] or [0] * 3) == 3
        ep = episodes.setdefault(row["episode"], len(episodes))
        assert (got["index"], got["episode_index"], got["task_index"]) == (i, ep, 0)
        assert got["frame_index"] == sum(r["episode"] == row["episode"] for r in rows[:i])
    assert ds[-1]["g_u"] is None and ds[-1]["z_cam"] is None and ds[-1]["contact"] is None  # nulls stay null


def test_lerobot_metadata_is_what_lerobot_reads(store, lerobot):
    """What LeRobot 0.6.2 (commit 7427f318) reads: DatasetInfo's fields, DEFAULT_FEATURES, the episodes table's
    data/ and meta/episodes/ indices and frame ranges, tasks.parquet indexed by task, stats per feature."""
    info = json.loads((lerobot / "meta/info.json").read_text())
    dataset_info_fields = {"codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks",
                           "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path",
                           "robot_type", "splits"}
    assert set(info) == dataset_info_fields and info["codebase_version"] == "v3.0" and info["fps"] > 0
    assert info["data_path"].format(chunk_index=0, file_index=0) == "data/chunk-000/file-000.parquet"
    assert (info["total_frames"], info["total_episodes"], info["total_tasks"]) == (101, 21, 1)
    feats = info["features"]
    for k, dtype in {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                     "task_index": "int64"}.items():
        assert feats[k]["dtype"] == dtype and feats[k]["shape"] == [1]
    assert feats[RGB] == {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]}
    assert feats[DEPTH]["dtype"] == "image" and feats[DEPTH]["info"] == {"is_depth_map": True, "depth_unit": "m"}
    assert feats["T_base_cam"]["shape"] == [16] and feats["q"]["shape"] == [6] and feats["split"]["dtype"] == "string"
    for name, f in feats.items():  # every feature has what LeRobot's get_hf_features_from_features reads
        assert {"dtype", "shape", "names"} <= set(f), name
    schema = pq.read_schema(lerobot / "data/chunk-000/file-000.parquet")
    assert schema.names == list(feats)  # the data files hold exactly the features info.json declares
    eps = pq.read_table(lerobot / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(21)) and eps[-1]["dataset_to_index"] == 101
    for a, b in zip(eps, eps[1:]):
        assert a["dataset_to_index"] == b["dataset_from_index"]
    assert {"tasks", "length", "data/chunk_index", "data/file_index", "meta/episodes/chunk_index",
            "meta/episodes/file_index"} <= set(eps[0])
    tasks = pq.read_table(lerobot / "meta/tasks.parquet").to_pandas()
    assert tasks.index.name == "task" and list(tasks["task_index"]) == [0]
    stats = json.loads((lerobot / "meta/stats.json").read_text())
    rows, frames = _store_rows(store)
    assert np.shape(stats[RGB]["mean"]) == (3, 1, 1) and 0 <= np.min(stats[RGB]["min"]) <= np.max(stats[RGB]["max"]) <= 1
    z = [r["z_cam"] for r in rows if r["z_cam"] is not None]
    assert stats["z_cam"]["mean"] == [pytest.approx(np.mean(z))] and stats["z_cam"]["count"] == [100]
    d = np.concatenate([f["depth"].ravel() for f in frames])
    assert stats[DEPTH]["max"] == [[[pytest.approx(float(np.nanmax(d)))]]]  # metres, not scaled
    card = (lerobot / "README.md").read_text()
    for name in feats:
        line = next(x for x in card.splitlines() if x.startswith(f"| `{name}` |"))
        assert not line.endswith("|  |"), f"{name} has no meaning in the card"
    assert "metres" in card and "v3.0" in card
    assert column_meanings()["z_cam"].startswith("the contact point's depth")


def test_a_plain_parquet_export_reads_back_exactly(store, tmp_path):
    out = tmp_path / "plain"
    assert cell_main(["data", "export", str(store), "--format", "parquet", "--out", str(out)]) == 0
    table = pq.read_table(out / "pokes.parquet").to_pylist()
    rows, frames = _store_rows(store)
    assert len(table) == len(rows)
    import PIL.Image

    for got, row, fr in zip(table, rows, frames):
        _check_record_columns(got, row)
        assert np.array_equal(np.array(PIL.Image.open(out / got["rgb_file"])), fr["rgb"])
        assert np.array_equal(np.load(out / got["depth_file"])["depth"], fr["depth"], equal_nan=True)


def test_export_refuses_a_folder_it_did_not_make(store, tmp_path, capsys):
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("mine")
    assert cell_main(["data", "export", str(store), "--out", str(theirs)]) == 1
    err = capsys.readouterr().err
    assert "no cell-data-export made it" in err and len(err.splitlines()) == 1
    assert [p.name for p in theirs.iterdir()] == ["notes.txt"] and (theirs / "notes.txt").read_text() == "mine"
    assert cell_main(["data", "export", str(tmp_path / "nostore"), "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_export_replaces_only_a_folder_of_its_own(store, tmp_path, capsys):
    ours = tmp_path / "ours"
    assert cell_main(["data", "export", str(store), "--format", "parquet", "--out", str(ours)]) == 0
    assert cell_main(["data", "export", str(store), "--out", str(ours)]) == 0  # a rerun replaces its own
    assert (ours / "meta/info.json").is_file() and not (ours / "pokes.parquet").exists()
    (ours / "training").mkdir()  # something a person put there since
    assert cell_main(["data", "export", str(store), "--out", str(ours)]) == 1
    assert "holds files no export wrote (training)" in capsys.readouterr().err and (ours / "training").is_dir()


def test_a_failed_export_leaves_out_untouched(store, tmp_path):
    """A frame that does not match its hash stops the export; OUT is as it was, no partial folder is left."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    rows, _ = _store_rows(copy)
    (copy / rows[50]["frame_file"]).write_bytes(b"damaged")
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(ExportError, match=rows[50]["uid"]):
        export(copy, out, "lerobot")
    assert list(out.iterdir()) == [] and not (tmp_path / ".out.partial").exists()


def test_cell_train_on_an_export_gives_the_same_metrics_as_on_the_store(store, lerobot, tmp_path, capsys):
    from model.config import TrainConfig
    from model.train import train

    with ExportReader(lerobot) as ex, Store.open(store, readonly=True) as s:
        assert [r["uid"] for r in ex.rows(labelled=True)] == [r["uid"] for r in s.rows(labelled=True)]
    settings = {"epochs": 1, "image_size": 32, "min_train": 8, "device": "cpu"}
    cfg = TrainConfig.from_dict(settings)  # what `cell train --set ...` below trains with
    a = train(store, cfg, tmp_path / "a", registry=False, progress=False)
    b = train(lerobot, cfg, tmp_path / "b", registry=False, progress=False)
    keys = ("val_n", "val_rmse_mm", "val_mae_mm", "test_n", "test_rmse_mm", "val_sensor_rmse_mm", "val_by")
    assert a["metrics"]["val_n"] > 0 and a["metrics"]["test_n"] > 0
    assert {k: a["metrics"][k] for k in keys} == {k: b["metrics"][k] for k in keys}  # exactly
    sets = [x for k, v in settings.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    assert cell_main(["train", "--data", str(lerobot), "--out", str(tmp_path / "c"), "--no-registry", *sets]) == 0
    m = a["metrics"]
    assert f"val: RMSE {m['val_rmse_mm']:.1f} mm, MAE {m['val_mae_mm']:.1f} mm over {m['val_n']} picks" in capsys.readouterr().out


def test_rerun_reads_the_export_as_a_lerobot_v3_dataset(lerobot):
    """A second, independent reader of LeRobot's format: Rerun's (rerun.experimental.LeRobotReader)."""
    from rerun.experimental import LeRobotReader

    reader = LeRobotReader(lerobot)
    assert reader.version == "v3" and reader.episodes() == list(range(21))
    lengths = [e["length"] for e in pq.read_table(lerobot / "meta/episodes/chunk-000/file-000.parquet").to_pylist()]
    for episode in (0, 20):
        rows = {}
        for chunk in reader.stream(episode).to_chunks():
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        assert rows[f"/{RGB}"] == rows[f"/{DEPTH}"] == rows["/z_cam"] == lengths[episode], episode
