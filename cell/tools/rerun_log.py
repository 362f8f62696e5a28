"""The cell in Rerun: a store or an export replayed (`cell data view DIR --rerun`), or a running cell's store
followed as records land (`cell view --rerun`).

Both read the store read-only (`model.data.open_store`, which also reads exports), in their own process:
the pick loop is never called, waited on or slowed beyond what any reader of its store costs. Entities:

    camera/rgb, camera/depth          I and D before each poke (depth in metres, NaN = hole)
    camera/rgb/g                      the contact pixel g, green on a seal, red otherwise, labelled
    model/depth, model/sigma          the promoted model's depth and its standard deviation (m), where one exists
    poke/y, poke/z_cam, poke/z        the label, the target depth and the tooltip height (m)
    poke/outcome                      the stop reason, as a text log
    world/tooltip                     the tooltip's contact points of the episode so far (base frame, m)
    world/camera                      T_base_cam and the pinhole of the camera (static)
    status/success_rate, status/picks the running success rate and count
    status/state                      `cell view`: the daemon's state as its control socket reports it, on each change
Timelines: `poke` (the store's record id), `time` (the poke's UNIX time), `episode`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

APP_ID = "dbp_cell"
TRAIL = 200  # contact points of an episode kept in the tooltip path


def recording(save: str | Path | None, name: str):
    """A Rerun recording stream: into FILE.rrd with `save`, else into a viewer it spawns."""
    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=name)
    if save:
        rec.save(str(save))
    else:
        rec.spawn()
    return rec


class PokeLogger:
    """Logs records, one at a time, to a recording stream."""

    def __init__(self, rec, predictor=None):
        self.rec, self.predictor = rec, predictor
        self.picks = self.successes = 0
        self.episode, self.trail = None, []
        self.camera_logged = False

    def _camera(self, row: dict) -> None:
        import rerun as rr

        T = np.asarray(row["T_base_cam"], float).reshape(4, 4)
        k = row["intrinsics"]
        self.rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        self.rec.log("world/camera", rr.Pinhole(focal_length=[k["fx"], k["fy"]], principal_point=[k["ppx"], k["ppy"]],
                                                width=row["width"], height=row["height"]), static=True)
        self.camera_logged = True

    def log(self, row: dict, rgb: np.ndarray, depth: np.ndarray) -> None:
        import rerun as rr

        rec = self.rec
        if not self.camera_logged:
            self._camera(row)
        rec.set_time("poke", sequence=int(row["id"]))
        rec.set_time("time", timestamp=float(row["time"]))
        rec.set_time("episode", sequence=int(row["episode"]))
        rec.log("camera/rgb", rr.Image(rgb))
        rec.log("camera/depth", rr.DepthImage(np.nan_to_num(depth, nan=0.0), meter=1.0))
        y = int(row["y"])
        if row.get("g_u") is not None:
            label = f"y={y} {row['reason']}" + (f" z_cam={row['z_cam']:.4f} m" if row.get("z_cam") is not None else "")
            rec.log("camera/rgb/g", rr.Points2D([[row["g_u"], row["g_v"]]], radii=3.0, labels=[label],
                                                colors=[[40, 200, 60] if y else [220, 50, 40]]))
        rec.log("poke/y", rr.Scalars(float(y)))
        for k in ("z_cam", "z"):
            if row.get(k) is not None:
                rec.log(f"poke/{k}", rr.Scalars(float(row[k])))
        rec.log("poke/outcome", rr.TextLog(f"{row['uid']}: {row['reason']}, y={y}", level="INFO" if y else "WARN"))
        if row["episode"] != self.episode:
            self.episode, self.trail = row["episode"], []
        if row.get("contact") is not None:
            self.trail = [*self.trail[-(TRAIL - 1):], list(map(float, row["contact"]))]
            rec.log("world/tooltip", rr.LineStrips3D([self.trail]) if len(self.trail) > 1 else rr.Points3D(self.trail))
        self.picks, self.successes = self.picks + 1, self.successes + y
        rec.log("status/picks", rr.Scalars(float(self.picks)))
        rec.log("status/success_rate", rr.Scalars(self.successes / self.picks))
        if self.predictor is not None:
            z, v = self.predictor.predict(rgb, depth if self.predictor.use_depth else None)
            rec.log("model/depth", rr.DepthImage(z, meter=1.0))
            rec.log("model/sigma", rr.DepthImage(np.sqrt(np.maximum(v, 0)), meter=1.0))


def _predictor(model: str | Path | None):
    if model is None:
        return None
    from model.inference import NoModel, Predictor

    try:
        return Predictor.load(model, device="cpu")
    except (NoModel, ValueError):
        return None  # nothing promoted yet: the model's entities stay empty


def _log_rows(logger: PokeLogger, root: Path, rows, progress) -> int:
    from model.data import load_frame

    n = 0
    for row in rows:
        rgb, depth = load_frame({**row, "root": str(root)})
        logger.log(row, rgb, depth)
        n += 1
        if progress:
            progress(1)
    return n


def replay(root: Path, save: str | Path | None = None, model: str | Path | None = None,
           progress: Callable[[int], None] | None = None) -> int:
    """Log every record of a store or an export; returns how many."""
    from model.data import open_store

    rec = recording(save, f"replay:{Path(root).resolve()}")
    try:
        with open_store(root) as store:
            rows = store.rows()
        return _log_rows(PokeLogger(rec, _predictor(model)), root, rows, progress)
    finally:
        rec.flush()
        rec.disconnect()


def daemon_state(data_dir: Path) -> str | None:
    """The running daemon's state line (`cell status`'s first), or None with no daemon answering."""
    from cell.control import ControlError, request, socket_path

    if not socket_path(data_dir).exists():
        return None
    try:
        s = request(data_dir, "status", timeout=1.0)
    except ControlError:
        return None
    return f"{s.get('state')}" + (f" ({s['reason']})" if s.get("reason") else "") + f", episode {s.get('episode')}"


def follow(data_dir: Path, save: str | Path | None = None, poll_s: float = 1.0, max_pokes: int | None = None,
           until: Callable[[], bool] | None = None, progress: Callable[[int], None] | None = None) -> int:
    """Log a cell's store as it grows: what is there, then each new record as it lands (polled read-only every
    `poll_s`), with the promoted model's depth where one exists (reloaded when a newer one is promoted).
    Ends after `max_pokes`, when `until()` says so, or on Ctrl-C; returns how many were logged."""
    from model.data import open_store

    rec = recording(save, f"live:{Path(data_dir).resolve()}")
    logger, last, n, model_mtime, state = PokeLogger(rec), 0, 0, None, None
    current = Path(data_dir) / "registry" / "current.json"
    try:
        while True:
            mtime = current.stat().st_mtime if current.is_file() else None
            if mtime != model_mtime:
                logger.predictor, model_mtime = _predictor(data_dir if mtime else None), mtime
            rows = []
            if (Path(data_dir) / "store.sqlite").is_file():
                with open_store(data_dir) as store:
                    rows = store.rows(after_id=last, limit=None if max_pokes is None else max_pokes - n)
            if rows:
                n += _log_rows(logger, data_dir, rows, progress)
                last = rows[-1]["id"]
            now = daemon_state(data_dir)
            if now is not None and now != state:
                import rerun as rr

                rec.log("status/state", rr.TextLog(now))
                state = now
            if (max_pokes is not None and n >= max_pokes) or (until is not None and until()):
                return n
            time.sleep(poll_s)
    finally:
        rec.flush()
        rec.disconnect()
