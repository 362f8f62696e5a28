"""Exports of a store for people who train outside this project: LeRobot's dataset layout, or plain Parquet.

    model/export/features.py  the exported columns, derived from the store's record (store/record.py)
    model/export/write.py     `export`: streaming, atomic; the two layouts
    model/export/stats.py     meta/stats.json, accumulated while streaming
    model/export/card.py      the dataset card (README.md)
    model/export/read.py      `ExportReader`: an export read back as a store is (training, replay)

It lives in model/ because training reads exports (`model.data`), and model/ may not import cell/; it uses
pyarrow (and PIL for the images), imported where used, and reads stores through `store` only.
"""

from model.export.features import ExportError
from model.export.read import ExportReader, export_format, is_frame_locator, read_frame
from model.export.write import FORMATS, export, partial_dir

__all__ = ["FORMATS", "ExportError", "ExportReader", "export", "export_format", "is_frame_locator", "partial_dir",
           "read_frame"]
