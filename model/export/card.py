"""The dataset card (README.md beside the data, as the Hugging Face hub shows it).

Each record column's meaning is read from docs/store.md's `records` table, the one place it is written.
"""

from __future__ import annotations

import re
from pathlib import Path

from model.export.features import DEPTH, FPS, LEROBOT_CODEBASE_VERSION, RGB, STORE_ID

STORE_DOC = Path(__file__).resolve().parents[2] / "docs" / "store.md"


def column_meanings(doc: Path = STORE_DOC) -> dict[str, str]:
    """column -> meaning, from the `records` columns table of docs/store.md (empty when it is not there)."""
    if not doc.is_file():
        return {}
    text = doc.read_text().split("## `records` columns", 1)[-1].split("\n## ", 1)[0]
    out = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0] not in ("column", "---") and not set(cells[0]) <= {"-"}:
            for name in re.split(r",\s*", cells[0]):
                out[name] = cells[2]
    return out


_EXTRA = {
    RGB: "I: the RGB image before the attempt, PNG (H x W x 3 uint8)",
    DEPTH: "D: the sensor's depth aligned to the RGB image, a 32-bit float TIFF in metres along the optical axis, "
           "NaN where the sensor has no reading (a hole); lossless, the store's float32 values exactly",
    STORE_ID: "the record's row id in the store it came from (increasing in write order)",
    "timestamp": f"LeRobot's frame time: frame_index / fps (fps = {FPS}; pokes are irregular, the real UNIX time is `time`)",
    "frame_index": "the poke's index within its episode", "episode_index": "the episode's index in this export, from 0",
    "index": "the poke's index in this export, from 0", "task_index": "always 0 (meta/tasks.parquet)",
    "rgb_file": "the RGB image, PNG, relative to this folder",
    "depth_file": "the depth map, NPZ with one array `depth` (H x W float32 metres, NaN = hole)",
}

_READ_LEROBOT = f"""```python
import io, numpy as np, PIL.Image
from datasets import load_dataset
ds = load_dataset("parquet", data_files="data/*/*.parquet", split="train")
row = ds[0]
rgb = np.array(row["{RGB}"])                      # H x W x 3 uint8
depth = np.array(row["{DEPTH}"], np.float32)      # H x W metres, NaN = hole
g = (row["g_u"], row["g_v"]); y, z_cam = row["y"], row["z_cam"]
```
With pyarrow alone: `pyarrow.parquet.read_table(path)`; the images are `{{bytes, path}}` structs, and
`np.array(PIL.Image.open(io.BytesIO(cell["bytes"])))` decodes either (the depth TIFF keeps float32 metres)."""

_READ_PLAIN = """```python
import numpy as np, pyarrow.parquet as pq, PIL.Image
t = pq.read_table("pokes.parquet").to_pylist()
rgb = np.array(PIL.Image.open(t[0]["rgb_file"]))   # H x W x 3 uint8
depth = np.load(t[0]["depth_file"])["depth"]       # H x W float32 metres, NaN = hole
```"""


def card_text(fmt: str, info: dict, source: dict) -> str:
    meanings = {**column_meanings(), **_EXTRA}
    lines = ["---", "license: other", "task_categories:", "- robotics", "- depth-estimation"]
    if fmt == "lerobot":
        lines += ["tags:", "- LeRobot", "configs:", "- config_name: default", "  data_files: data/*/*.parquet"]
    lines += ["---", "", "# Depth by Poking: pokes of a suction cell", "",
              "One frame per poke (an attempt to pick an item with a suction tool), captured before the attempt, "
              "with where the tooltip touched (`g_u, g_v`), whether the vacuum sealed (`y`) and the surface depth "
              "the arm's forward kinematics measured there (`z`, `z_cam`): the tuple (I, D, g, y, z) of "
              "*Depth by Poking* (Goodrich, Kuefler, Richards). An episode is one bin fill (the stretch between two "
              "bin resets); `split` is the store's held-out split, whole episodes (`episode % 10 == 9` is `test`).",
              "", f"Exported from `{source['path']}` (cells: {', '.join(source['cells']) or '-'}): "
              f"{info['total_frames']} pokes in {info['total_episodes']} episodes.", ""]
    if fmt == "lerobot":
        lines += [f"Layout: LeRobot dataset format {LEROBOT_CODEBASE_VERSION} (as lerobot 0.6.2 writes it): "
                  "`data/chunk-*/file-*.parquet`, `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`, "
                  "`meta/episodes/chunk-000/file-000.parquet`. Images are embedded in the Parquet files, not videos: "
                  f"the depth map is marked `is_depth_map` with `depth_unit: m` in info.json. fps is {FPS}: frame "
                  "times are not a clock.", "", "## Reading it", "", _READ_LEROBOT]
    else:
        lines += ["Layout: `pokes.parquet` (one row per poke) and the images under `frames/`.", "",
                  "## Reading it", "", _READ_PLAIN]
    lines += ["", "Frames: `base` is the robot base (z up), `cam` the camera's optical frame (z forward, x right, "
              "y down); `T_base_cam` maps camera points to the base frame. Pixels are (u, v) = (column, row). "
              "SI units throughout. Null: not measured (no contact, not a simulation).", "",
              "## Features", "", "| feature | dtype | shape | meaning |", "|---|---|---|---|"]
    for name, f in info["features"].items():
        lines.append(f"| `{name}` | {f['dtype']} | {tuple(f['shape'])} | {meanings.get(name, '')} |")
    if fmt == "parquet":
        lines += [f"| `{k}` | string | (1,) | {_EXTRA[k]} |" for k in ("rgb_file", "depth_file")]
    return "\n".join(lines) + "\n"
