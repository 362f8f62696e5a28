"""The model registry in a data directory: `DIR/registry/`.

```
registry/
  v0001/model.pt      the model file (model/io.py)
  v0001/meta.json     version, created, config, metrics, data (per store: path, max record id, records),
                      promoted (bool) and why
  current.json        {"version", "model" (path relative to registry/), "metrics", "promoted_at"}
  history.jsonl       one line per registration and its promotion decision
  .lock               serialises writers (fcntl)
```
`current.json` is replaced atomically, so the daemon can poll and hot-load it at any moment. A new
version is promoted only when its validation RMSE (`metrics.val_rmse_mm`) is below the current one's; the
test split is for reports and decides nothing. The trainer scores both models on the same validation pokes,
those neither trained on (`model.train.compare_with_current`), and passes that as `comparison`; without it
the recorded metrics are compared. Before either, a model must beat the best sensor baseline on the same
validation pokes (`metrics.val_baseline*`, model.train.baseline_bar: every baseline fitted on the train split, the
plausibility-masked ones and the constant among them): a model the sensor alone beats is kept, not promoted.
A version registered before the validation split existed has only
`metrics.test_rmse_mm` (no `val_rmse_mm` key): the number it was promoted on, which stands in for its validation RMSE
(`score`). A version with neither is kept but never promoted.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shutil
import stat
import time
from pathlib import Path

from store.files import atomic_write_json, fsync_dir, inside

METRIC = "val_rmse_mm"
LEGACY_METRIC = "test_rmse_mm"  # what versions from before the validation split were promoted on


def score(metrics: dict | None) -> tuple[float | None, str]:
    """The RMSE (mm) a version is promoted on and its key: `val_rmse_mm` (None with no validation pokes), or
    `test_rmse_mm` for metrics with no `val_rmse_mm` key at all (a trainer from before the validation split)."""
    metrics = metrics or {}
    if METRIC in metrics:
        return metrics[METRIC], METRIC
    return metrics.get(LEGACY_METRIC), LEGACY_METRIC


def _baseline_verdict(metrics: dict) -> tuple[bool, str] | None:
    """Whether the model beats the best sensor baseline on the same validation pokes (`metrics.val_baseline*`,
    model.train.baseline_bar), and why; None where the metrics hold no such comparison."""
    name, b, m, n = (metrics.get(k) for k in ("val_baseline", "val_baseline_rmse_mm", "val_baseline_model_rmse_mm", "val_baseline_n"))
    if name is None or b is None or m is None:
        return None
    if m < b:
        return True, f"val RMSE {m:.2f} mm beats the best sensor baseline {name}'s {b:.2f} mm on the same {n} validation pokes"
    return False, f"val RMSE {m:.2f} mm does not beat the best sensor baseline {name}'s {b:.2f} mm on the same {n} validation pokes"


class RegistryError(RuntimeError):
    """A registry that cannot be read or written; the message names the folder, version or file."""


MAX_POINTER_BYTES = 1 << 20  # current.json is a few hundred bytes


def _read_small(path: Path) -> bytes:
    """A regular file's bytes, at most MAX_POINTER_BYTES (a FIFO or a device is refused before it is read)."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        raw = os.read(fd, MAX_POINTER_BYTES + 1)
    finally:
        os.close(fd)
    if len(raw) > MAX_POINTER_BYTES:
        raise OSError(errno.EFBIG, f"larger than {MAX_POINTER_BYTES} bytes", str(path))
    return raw


def _shown(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def registry_dir(path: str | Path) -> Path:
    """A data directory (has store.sqlite) maps to its `registry/`; anything else is taken as is."""
    path = Path(path)
    if (path / "store.sqlite").exists() or (path / "registry").is_dir():
        return path / "registry"
    return path


class Registry:
    def __init__(self, path: str | Path):
        self.root = registry_dir(path)

    # ------------------------------------------------------------------------------------ reading
    def versions(self) -> list[dict]:
        out = []
        for d in sorted(self.root.glob("v[0-9][0-9][0-9][0-9]*")):
            meta = d / "meta.json"
            if meta.is_file():
                out.append(json.loads(meta.read_text()))
        return out

    def get(self, version: str) -> dict:
        meta = self.root / version / "meta.json"
        if not meta.is_file():
            raise RegistryError(f"{self.root}: no version {version}")
        return json.loads(meta.read_text())

    def current(self) -> dict | None:
        """The promoted version's pointer (with `path`, the model file's absolute path), or None before the first.
        RegistryError, one line naming current.json, where it is not a pointer into this registry."""
        return self._pointer()

    def poll_current(self) -> dict | None:
        """`current()` for a poller (the daemon, between attempts). A trainer command of the operator's own may
        write the pointer in place, so a pointer that is not whole is a RegistryError now and read whole at
        the next poll; the poller warns and goes on without a model meanwhile."""
        return self._pointer()

    def _pointer(self) -> dict | None:
        """current.json, checked: a JSON object whose `model` is a path that resolves inside the registry (a
        pointer to /tmp/outside/model.pt is never loaded, whatever wrote it), `version` a string, `metrics` an
        object."""
        p = self.root / "current.json"
        try:
            raw = _read_small(p)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise RegistryError(f"{p}: cannot read ({exc.strerror or exc})") from None
        try:
            cur = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RegistryError(f"{p}: not a JSON pointer to a model ({exc})") from None
        if not isinstance(cur, dict):
            raise RegistryError(f"{p}: holds a JSON {type(cur).__name__}, not an object naming a model")
        model, version, metrics = cur.get("model"), cur.get("version"), cur.get("metrics")
        if not isinstance(model, str) or not model or "\0" in model:
            raise RegistryError(f"{p}: `model` must be a path inside {self.root} (got {_shown(model)})")
        if version is not None and not isinstance(version, str):
            raise RegistryError(f"{p}: `version` must be a string (got {_shown(version)})")
        if metrics is not None and not isinstance(metrics, dict):
            raise RegistryError(f"{p}: `metrics` must be an object (got {_shown(metrics)})")
        cur["path"] = str(self._inside(model, p))
        return cur

    def _inside(self, rel: str, source: Path) -> Path:
        """The file `rel` (read from `source`) names under the registry, symlinks resolved; RegistryError where
        it resolves outside it (an absolute path, `..`, a link out): the store's one path check."""
        path = inside(self.root, rel)
        if path is None:
            target = os.path.realpath(os.path.join(self.root, str(rel)))
            raise RegistryError(f"{source}: `model` {rel!r} resolves to {target}, outside the registry "
                                f"{self.root.resolve()}: not loaded")
        return path.resolve()

    # ------------------------------------------------------------------------------------ writing
    @contextlib.contextmanager
    def _locked(self):
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / ".lock", "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def _next_version(self) -> str:
        nums = [int(d.name[1:]) for d in self.root.glob("v[0-9]*") if d.name[1:].isdigit()]
        return f"v{max(nums, default=0) + 1:04d}"

    def register(self, model_file: str | Path, config: dict, metrics: dict, data: list[dict],
                 promote: str = "if_better", note: str | None = None, comparison: dict | None = None) -> dict:
        """Copy a model file in as a new version and decide its promotion (`if_better`, `always`,
        `never`). `comparison`: both models' validation RMSE on the same pokes (`{"version", "n",
        "candidate_rmse_mm", "current_rmse_mm"}`), used when it is about the current version. Returns the
        version's meta (with `promoted`, `reason` and `comparison`)."""
        if promote not in ("if_better", "always", "never"):
            raise ValueError(f"promote: {promote!r} is not if_better, always or never")
        with self._locked():
            version = self._next_version()
            vdir = self.root / version
            tmp = self.root / f".{version}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            shutil.copyfile(model_file, tmp / "model.pt")
            try:
                cur, broken = self.current(), None
            except RegistryError as exc:  # a damaged pointer: the new version may replace it
                cur, broken = None, str(exc)
            promoted, reason = self._decide(metrics, cur, promote, comparison)
            if broken:
                reason += f" (the pointer it replaces was unusable: {broken})" if promoted else f" ({broken})"
            meta = {"version": version, "created": time.time(), "config": config, "metrics": metrics,
                    "data": data, "records": sum(d.get("records", 0) for d in data),
                    "max_ids": {d["path"]: d["max_id"] for d in data if "path" in d},
                    "promoted": promoted, "reason": reason, "previous": cur["version"] if cur else None,
                    "comparison": comparison, "note": note}
            atomic_write_json(tmp / "meta.json", meta)
            tmp.rename(vdir)  # the version appears complete or not at all
            fsync_dir(self.root)
            if promoted:
                self._point_to(version, metrics)
            with open(self.root / "history.jsonl", "a") as f:
                f.write(json.dumps({"time": meta["created"], "version": version, "promoted": promoted,
                                    "reason": reason, METRIC: metrics.get(METRIC),
                                    LEGACY_METRIC: metrics.get(LEGACY_METRIC)}) + "\n")
        return meta

    @staticmethod
    def _decide(metrics: dict, cur: dict | None, promote: str, comparison: dict | None) -> tuple[bool, str]:
        new, key = score(metrics)
        name = "val" if key == METRIC else "test"
        if promote == "never":
            return False, "promotion not requested"
        if promote == "always":
            return True, "promoted on request"
        if new is None:
            return False, "no validation RMSE (no validation pokes yet)"
        # First the bar every model must clear (the sensor alone could do as well), then the current model.
        bar = _baseline_verdict(metrics)
        if bar is not None and not bar[0]:
            return bar
        promoted, reason = Registry._against_current(metrics, cur, comparison, new, name)
        return promoted, reason + (f"; {bar[1]}" if bar is not None and promoted else "")

    @staticmethod
    def _against_current(metrics: dict, cur: dict | None, comparison: dict | None, new: float, name: str) -> tuple[bool, str]:
        if cur is None:
            return True, f"first model: {name} RMSE {new:.2f} mm"
        c = comparison or {}
        if c.get("version") == cur["version"] and c.get("n") and None not in (c.get("candidate_rmse_mm"), c.get("current_rmse_mm")):
            a, b = c["candidate_rmse_mm"], c["current_rmse_mm"]
            verdict = "beats" if a < b else "does not beat"
            return a < b, f"val RMSE {a:.2f} mm {verdict} {cur['version']}'s {b:.2f} mm on the same {c['n']} validation pokes"
        old, old_key = score(cur.get("metrics"))
        if old is None:
            return True, f"{name} RMSE {new:.2f} mm; {cur['version']} has none to beat"
        theirs = f"{cur['version']}'s {old:.2f} mm" + ("" if old_key == METRIC else " (its test RMSE: it predates the validation split)")
        return (True, f"{name} RMSE {new:.2f} mm beats {theirs}") if new < old else \
            (False, f"{name} RMSE {new:.2f} mm does not beat {theirs}")

    def _point_to(self, version: str, metrics: dict) -> None:
        atomic_write_json(self.root / "current.json", {"version": version, "model": f"{version}/model.pt",
                                                       "metrics": metrics, "promoted_at": time.time()})

    def promote(self, version: str) -> None:
        """Make `version` current regardless of its metrics (an operator's rollback)."""
        with self._locked():
            meta = self.get(version)
            self._point_to(version, meta["metrics"])
