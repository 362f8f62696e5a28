"""The exported record: one row per poke, its columns derived from the store's `records` table.

Every store column (`store.record.COLUMNS`) becomes a column of the same name and meaning (docs/store.md),
but the store's own bookkeeping (`frame_file`, `frame_sha256`): the images travel in the export instead.
SQL types map to Parquet ones (REAL -> float64, INTEGER -> int64, TEXT -> string, NULL kept as null), the
JSON columns that are arrays become fixed-size float64 lists (`T_base_cam` 4 x 4, `contact` 3, `q` one per
joint) and the others stay JSON text. The store's row id is `store_id`. LeRobot's own columns (timestamp,
frame_index, episode_index, index, task_index) and the two images are added by `frame_features`.

Images: RGB as PNG and the sensor's depth as a 32-bit float TIFF in metres (NaN = hole, exactly the store's
float32 values), both as Hugging Face `Image` structs `{bytes, path}` embedded in the Parquet file, as
LeRobot stores images that are not videos (its depth maps: TIFF, `info.is_depth_map`, `info.depth_unit`).
"""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np

from store.record import COLUMNS, JSON_COLUMNS

LEROBOT_CODEBASE_VERSION = "v3.0"  # LeRobot's dataset format (lerobot 0.6.2, commit 7427f318)
FPS = 1  # pokes are irregular in time: LeRobot's timestamp is frame_index / FPS, the real time is `time`
TASK = "pick an item from the bin with the suction tool (one poke per frame)"
RGB, DEPTH = "observation.images.rgb", "observation.images.depth"
STORE_ID = "store_id"
NOT_EXPORTED = ("frame_file", "frame_sha256")  # the store's bookkeeping: the export carries the images
# JSON arrays -> fixed-size float64 lists (q: one per joint). T_base_cam is flattened row-major to 16, as LeRobot's
# features are vectors (Rerun's LeRobot reader, for one, reads no nested lists); `store_row` gives it back 4 x 4.
ARRAY_SHAPES = {"T_base_cam": (16,), "contact": (3,), "q": None}
ARRAY_NAMES = {"T_base_cam": [f"r{r}c{c}" for r in range(4) for c in range(4)], "contact": ["x", "y", "z"]}
LEROBOT_INDEX = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                 "task_index": "int64"}
_SQL_DTYPE = {"REAL": "float64", "INTEGER": "int64", "TEXT": "string"}


class ExportError(ValueError):
    """A store or an export that cannot be converted or read; the message names it and the problem."""


def record_features(q_joints: int | None) -> dict[str, dict]:
    """The record's columns as LeRobot `info.json` features (dtype, shape, names), in store order."""
    feats: dict[str, dict] = {STORE_ID: {"dtype": "int64", "shape": [1], "names": None}}
    for name, sql in COLUMNS.items():
        if name in NOT_EXPORTED:
            continue
        if name in ARRAY_SHAPES:
            shape = ARRAY_SHAPES[name] or (q_joints or 0,)
            if name == "q" and not q_joints:
                continue  # no record has joint angles
            names = [f"joint_{i}" for i in range(shape[0])] if name == "q" else ARRAY_NAMES[name]
            feats[name] = {"dtype": "float64", "shape": list(shape), "names": names}
        else:
            feats[name] = {"dtype": _SQL_DTYPE[sql.split()[0]], "shape": [1], "names": None}
    return feats


def image_features(height: int, width: int) -> dict[str, dict]:
    return {RGB: {"dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channels"]},
            DEPTH: {"dtype": "image", "shape": [height, width, 1], "names": ["height", "width", "channels"],
                    "info": {"is_depth_map": True, "depth_unit": "m"}}}


def frame_features(height: int, width: int, q_joints: int | None) -> dict[str, dict]:
    """Every column of a LeRobot export's data files."""
    index = {k: {"dtype": d, "shape": [1], "names": None} for k, d in LEROBOT_INDEX.items()}
    return {**image_features(height, width), **record_features(q_joints), **index}


# ----------------------------------------------------------------------------------- Arrow / HF types
def arrow_type(feature: dict):
    import pyarrow as pa

    dtype, shape = feature["dtype"], feature["shape"]
    if dtype == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = {"float64": pa.float64(), "float32": pa.float32(), "int64": pa.int64(), "string": pa.string()}[dtype]
    if list(shape) == [1]:
        return scalar
    for n in reversed(shape):
        scalar = pa.list_(scalar, n)
    return scalar


def hf_feature(feature: dict) -> dict:
    """The Hugging Face `datasets` feature (its JSON form), as `datasets.Features.to_dict` writes it."""
    if feature["dtype"] == "image":
        return {"_type": "Image"}
    out = {"dtype": feature["dtype"], "_type": "Value"}
    if list(feature["shape"]) == [1]:
        return out
    for n in reversed(feature["shape"]):
        out = {"_type": "List", "feature": out, "length": n}
    return out


def arrow_schema(features: dict[str, dict]):
    """The Parquet schema, with the `huggingface` metadata that makes `datasets` decode the images."""
    import pyarrow as pa

    hf = {"info": {"features": {k: hf_feature(f) for k, f in features.items()}}}
    return pa.schema([(k, arrow_type(f)) for k, f in features.items()], metadata={"huggingface": json.dumps(hf)})


# -------------------------------------------------------------------------------------- conversions
def png_bytes(rgb: np.ndarray) -> bytes:
    """Lossless PNG at zlib level 1 (LeRobot's default); OpenCV's encoder, a few times faster than PIL's."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ExportError(f"cannot encode a {rgb.shape} image as PNG")
    return buf.tobytes()


def tiff_bytes(depth: np.ndarray) -> bytes:
    """A 32-bit float TIFF, uncompressed (as LeRobot writes raw depth maps); OpenCV's encoder, far faster than PIL's."""
    import cv2

    ok, buf = cv2.imencode(".tiff", np.ascontiguousarray(depth, dtype=np.float32), [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    if not ok:
        raise ExportError(f"cannot encode a {depth.shape} depth map as TIFF")
    return buf.tobytes()


def decode_image(data: bytes) -> np.ndarray:
    """PNG RGB -> H x W x 3 uint8; float TIFF depth -> H x W float32 metres."""
    import PIL.Image

    return np.array(PIL.Image.open(io.BytesIO(data)))


def record_values(row: dict[str, Any], features: dict[str, dict]) -> dict[str, Any]:
    """A store row (JSON columns decoded) as the export's column values."""
    out: dict[str, Any] = {STORE_ID: int(row["id"])}
    for name in record_features(1):  # the names; shapes come from `features`
        if name == STORE_ID or name not in features:
            continue
        value = row.get(name)
        if name in ARRAY_SHAPES and value is not None:
            arr = np.asarray(value, np.float64).reshape(-1)
            if list(arr.shape) != features[name]["shape"]:
                raise ExportError(f"record {row['uid']}: {name} has shape {list(arr.shape)}, the export's is "
                                  f"{features[name]['shape']} (one export holds one robot's records)")
            value = arr.tolist()
        elif name in JSON_COLUMNS and value is not None:
            value = json.dumps(value)
        out[name] = value
    return out


def store_row(values: dict[str, Any]) -> dict[str, Any]:
    """An export row's record columns back as the store's row (`id`, JSON columns decoded): what training
    and replay read, whichever the source."""
    row = {"id": int(values[STORE_ID])}
    for name in COLUMNS:
        if name in NOT_EXPORTED:
            continue
        value = values.get(name)
        if name in JSON_COLUMNS and isinstance(value, str):
            value = json.loads(value)
        elif name in ARRAY_SHAPES and value is not None:
            value = np.asarray(value, np.float64).reshape((4, 4) if name == "T_base_cam" else -1).tolist()
        row[name] = value
    return row
