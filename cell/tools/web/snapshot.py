"""What the operator's page shows, gathered without touching the pick loop: the daemon's status through the
control socket (one short request), the last pokes, the model history and the alerts read from the data
directory read-only (store/reader.py, the registry's files, the daemon's log)."""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from cell.control import ControlError, request
from store import DB_NAME, PokeExtra, StoreError, StoreReader, read_frame

LAST_POKES = 12  # table rows, and the marks drawn on the frame
STATUS_TIMEOUT_S = 2.0  # a daemon that does not answer in this is shown as not answering
LOG_TAIL_BYTES = 256 << 10  # of logs/cell.jsonl, read for the alerts
MAX_ALERTS = 20
POKE_COLUMNS = ("id", "time", "episode", "bin", "y", "reason", "g_u", "g_v", "z", "z_cam", "frame_file", "extra",
                "width", "height")


def classify(state: str | None, reason: str | None) -> str:
    """The state's kind for the page's colour and headline: running, protective_stop, camera, disk_full,
    awaiting_reset, paused, stopped, starting, offline."""
    if state in (None, "offline"):
        return "offline"
    r = (reason or "").lower()
    if state == "paused":
        for key, kind in (("protective stop", "protective_stop"), ("camera", "camera"), ("disk full", "disk_full")):
            if r.startswith(key):
                return kind
        return "paused"
    return str(state)


def rmse_interval(rmse: float | None, n: int | None, level: float = 0.95) -> list[float] | None:
    """A 95 % interval of an RMSE over n points from n alone (chi-square, taking the errors as normal with zero
    mean): the registry keeps n and the RMSE, not the errors a bootstrap would need."""
    if rmse is None or not n or n < 2 or not math.isfinite(rmse):
        return None
    from scipy.stats import chi2
    a = (1 - level) / 2
    ss = n * rmse ** 2
    return [math.sqrt(ss / chi2.ppf(1 - a, n)), math.sqrt(ss / chi2.ppf(a, n))]


def model_history(data_dir: Path) -> list[dict[str, Any]]:
    """Every registered version, newest first: n, validation RMSE with its interval, sensor RMSE, promoted or
    not and why (model/registry.py's meta.json files)."""
    root = Path(data_dir) / "registry"
    out = []
    for d in sorted(root.glob("v[0-9][0-9][0-9][0-9]*"), reverse=True):
        try:
            meta = json.loads((d / "meta.json").read_text())
        except (OSError, ValueError):
            continue  # being written (a version appears by rename, so only a foreign file lands here)
        m = meta.get("metrics") or {}
        key = "val" if "val_rmse_mm" in m else "test"
        rmse, n = m.get(f"{key}_rmse_mm"), m.get(f"{key}_n")
        out.append({"version": meta.get("version", d.name), "created": meta.get("created"), "split": key,
                    "n": n, "rmse_mm": rmse, "ci_mm": rmse_interval(rmse, n),
                    "sensor_rmse_mm": m.get("val_sensor_rmse_mm" if key == "val" else "sensor_rmse_mm"),
                    "train_n": m.get("train_n"), "promoted": bool(meta.get("promoted")), "reason": meta.get("reason")})
    return out


ALERT_EVENTS = {  # log event -> severity; a pause is an alarm, the rest warnings
    "model_load_failed": "warning", "store_close_failed": "alarm", "park_failed": "warning",
    "program_stopped": "warning", "end_of_recording": "info", "swept": "info",
}


def alerts(data_dir: Path) -> list[dict[str, Any]]:
    """The log's faults, newest first: every pause or reset with its reason, failed retrains and model loads."""
    path = Path(data_dir) / "logs" / "cell.jsonl"
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.seek(max(0, f.tell() - LOG_TAIL_BYTES))
            raw = f.read()
    except OSError:
        return []
    lines = raw.decode("utf-8", "replace").splitlines()[1 if size else 0:]  # a cut first line is dropped
    out = []
    for line in lines:
        try:
            e = json.loads(line)
        except ValueError:
            continue  # the line being written
        ev = e.get("event")
        if ev == "state" and e.get("reason"):
            sev = "alarm" if e.get("state") == "paused" and e["reason"] != "paused by the operator" else "info"
            out.append({"t": e.get("t"), "severity": sev, "text": f"{e['state']}: {e['reason']}"})
        elif ev == "retrain_done" and e.get("rc"):
            out.append({"t": e.get("t"), "severity": "warning", "text": f"retrain failed (exit {e['rc']})"})
        elif ev in ALERT_EVENTS:
            detail = e.get("error") or ", ".join(f"{k} {v}" for k, v in e.items() if k not in ("t", "event"))
            out.append({"t": e.get("t"), "severity": ALERT_EVENTS[ev], "text": f"{ev.replace('_', ' ')}: {detail}"})
    return out[::-1][:MAX_ALERTS]


def _finite(x: Any) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


class PokeTable:
    """The last pokes as the page's table rows; the sensor's depth at g read once per record from its frame."""

    def __init__(self, data_dir: Path):
        self.root = Path(data_dir)
        self._sensor: OrderedDict[int, float | None] = OrderedDict()

    def _sensor_at_g(self, row: dict[str, Any]) -> float | None:
        rid = int(row["id"])
        if rid not in self._sensor:
            value = None
            try:
                depth = read_frame(self.root, row["frame_file"], keys=["depth"])["depth"]
                u, v = int(round(row["g_u"])), int(round(row["g_v"]))
                if 0 <= v < depth.shape[0] and 0 <= u < depth.shape[1] and depth[v, u] > 0:
                    value = _finite(depth[v, u])
            except (OSError, ValueError, KeyError, TypeError):
                pass  # a frame that cannot be read shows as a blank cell, not an error
            self._sensor[rid] = value
            while len(self._sensor) > 4 * LAST_POKES:
                self._sensor.popitem(last=False)
        return self._sensor[rid]

    def rows(self, store: StoreReader) -> list[dict[str, Any]]:
        last = store.last_id()
        rows = store.rows(list(POKE_COLUMNS), after_id=max(0, last - LAST_POKES))
        out = []
        for r in rows[::-1]:
            extra: PokeExtra = r.get("extra") or {}
            ap = extra.get("approach") or {}
            model = ap.get("source") == "model"
            has_g = r["g_u"] is not None and r["g_v"] is not None
            out.append({"id": r["id"], "time": r["time"], "episode": r["episode"], "bin": r["bin"], "y": r["y"],
                        "reason": r["reason"], "g": [r["g_u"], r["g_v"]] if has_g else None,
                        "size": [r["width"], r["height"]], "z": r["z"], "label_z_cam": r["z_cam"],
                        "sensor_z_cam": self._sensor_at_g(r) if has_g else None,
                        "model_z_cam": _finite(ap.get("z_hat_cam")) if model else None,
                        "model_sigma": _finite(ap.get("sigma")) if model else None,
                        "guided": bool(ap.get("guided")), "frame_file": r["frame_file"]})
        return out


class Snapshots:
    """The page's whole picture, built at most every `min_interval` s however many pages watch."""

    def __init__(self, data_dir: Path, min_interval: float = 0.5):
        self.data_dir, self.min_interval = Path(data_dir), min_interval
        self.table = PokeTable(self.data_dir)
        self._files: dict[str, tuple[Any, Any]] = {}  # what -> (the files' stamp, what was read from them)
        self._lock = threading.Lock()
        self._last: tuple[float, dict[str, Any]] | None = None

    def status(self) -> dict[str, Any]:
        try:
            s = request(self.data_dir, "status", timeout=STATUS_TIMEOUT_S)
            s.pop("ok", None)
        except ControlError as exc:
            s = {"state": "offline", "reason": str(exc)}
        s["kind"] = classify(s.get("state"), s.get("reason"))
        return s

    def pokes(self) -> tuple[list[dict[str, Any]], str | None]:
        if not (self.data_dir / DB_NAME).is_file():
            return [], f"no store yet in {self.data_dir}"
        try:
            with StoreReader.open(self.data_dir) as store:
                return self.table.rows(store), None
        except (StoreError, sqlite3.Error) as exc:
            return [], f"cannot read the store: {exc}"

    def _unless_unchanged(self, what: str, path: Path, read):
        """read(data_dir), again only once `path` has changed (its size and time): the log and the registry are
        read once per change, not once per push."""
        try:
            st = path.stat()
            stamp = (st.st_mtime_ns, st.st_size)
        except OSError:
            stamp = None
        cached = self._files.get(what)
        if cached is None or cached[0] != stamp or stamp is None:
            cached = self._files[what] = (stamp, read(self.data_dir))
        return cached[1]

    def build(self) -> dict[str, Any]:
        pokes, store_error = self.pokes()
        return {"t": time.time(), "status": self.status(), "pokes": pokes, "store_error": store_error,
                "models": self._unless_unchanged("models", self.data_dir / "registry", model_history),
                "alerts": self._unless_unchanged("alerts", self.data_dir / "logs" / "cell.jsonl", alerts),
                "frame_id": pokes[0]["id"] if pokes else None}

    def get(self) -> dict[str, Any]:
        with self._lock:
            now = time.monotonic()
            if self._last is None or now - self._last[0] >= self.min_interval:
                self._last = (now, self.build())
            return self._last[1]
