"""Periodic retraining without waiting: every `retrain.every` new records the daemon starts the
trainer in its own process, polls it between attempts, and picks up the model it promotes. The trainer
promotes on the validation split (`model.registry`), which a store has from its first pokes, so the first
retrain of a new store (after `retrain.every` records, 500 by default) gives it a model; the test split is
only reported (`retrain_done`'s `test_rmse_mm`, `cell status`)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cell.config import Config
from model.parent_watch import ENV as PARENT_ENV
from model.parent_watch import alive, identity
from model.registry import Registry, RegistryError
from store import Store

RETRY_BASE_S, RETRY_MAX_S = 30.0, 3600.0  # pause after a failed retrain: doubles per failure, up to an hour


def current_model(data_dir: Path, warn: Callable[[str], None] | None = None) -> dict[str, Any] | None:
    """The promoted model of the data directory's registry (`model.registry`), or None before the first and
    while its pointer is unusable (a corrupt current.json, a model outside the registry): `warn` is told why."""
    try:
        return Registry(Path(data_dir) / "registry").poll_current()
    except RegistryError as exc:
        if warn is not None:
            warn(str(exc))
        return None


class RetrainScheduler:
    def __init__(self, cfg: Config, data_dir: Path, store: Store, log: Callable[..., None]):
        self.cfg, self.data_dir, self.store, self.log = cfg, Path(data_dir), store, log
        self.proc: subprocess.Popen | None = None
        self.started_at = 0.0
        self.last = store.get_meta_json("retrain", {"last_id": 0})
        self._warned: str | None = None
        self.model = current_model(self.data_dir, self._bad_pointer)
        self.on_model: Callable[[dict[str, Any]], None] | None = None
        self.retry_at = 0.0  # after a failed retrain, not before this (time.time())
        self._reap_stale()

    def _bad_pointer(self, why: str) -> None:
        """The registry's pointer cannot be used: say so once (one line, and the log), run on without a model."""
        if why != self._warned:
            self._warned = why
            print(f"cell: warning: {why}; running without a model", file=sys.stderr, flush=True)
            self.log("model_pointer_unusable", error=why)

    def _reap_stale(self) -> None:
        """A trainer left by a daemon that was killed (it should have ended with it: model.parent_watch)
        would hold the training lock and fail every retrain after; stop it before anything starts."""
        stale = self.store.get_meta_json("retrain_proc")
        if stale and alive(stale["ident"]):
            pid = int(stale["ident"].split(":")[0])
            self.log("retrain_reap", pid=pid)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGTERM)
                deadline = time.monotonic() + 10
                while alive(stale["ident"]) and time.monotonic() < deadline:
                    time.sleep(0.1)
                if alive(stale["ident"]):
                    os.killpg(pid, signal.SIGKILL)
        if stale:
            self.store.set_meta("retrain_proc", None)

    def command(self) -> list[str]:
        r = self.cfg.retrain
        cfg_path = str(self.cfg.source) if self.cfg.source else ""
        if r.command:
            return [a.format(data=self.data_dir, config=cfg_path, python=sys.executable) for a in r.command]
        cmd = [sys.executable, "-m", "model.train", "--data", str(self.data_dir), "--registry"]
        return cmd + (["--config", cfg_path] if cfg_path else [])

    @property
    def running(self) -> bool:
        return self.proc is not None

    def poll(self) -> None:
        """Call between attempts: reaps a finished trainer, starts one when enough new data is in."""
        if self.proc is not None:
            rc = self.proc.poll()
            if rc is None:
                return
            self._finished(rc)
        r = self.cfg.retrain
        newest = self.store.last_id()
        if r.enabled and newest - int(self.last.get("last_id", 0)) >= r.every and time.time() >= self.retry_at:
            self._start(newest)

    def _start(self, newest: int) -> None:
        logs = self.data_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        out = open(logs / f"train-{int(time.time())}.log", "ab")
        cmd = self.command()
        # The trainer leaves the pick loop a core and runs nicer than it.
        threads = self.cfg.retrain.threads or max(1, (os.cpu_count() or 1) - 1)
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), PARENT_ENV: identity()}
        # coreutils' nice lowers the priority before the trainer starts, so its threads and loader processes
        # inherit it (renicing afterwards would race them; preexec_fn is unsafe in a threaded daemon).
        nice = self.cfg.retrain.nice if shutil.which("nice") else 0
        launch = ["nice", "-n", str(nice), *cmd] if nice else cmd
        # Through the stdlib-only bootstrap: the kernel ends the trainer with the daemon, even mid-import.
        launch = [sys.executable, "-m", "model.parent_watch", *launch]
        # Its own session: a Ctrl-C meant for the daemon's terminal does not kill a training half-way.
        self.proc = subprocess.Popen(launch, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True, cwd=os.getcwd(), env=env)
        out.close()
        self.started_at, self._target_id = time.time(), newest
        self.store.set_meta("retrain_proc", {"ident": identity(self.proc.pid)})  # for the next daemon to reap
        self.log("retrain_start", pid=self.proc.pid, records=newest, command=cmd, threads=threads, nice=nice)

    def _finished(self, rc: int) -> None:
        took = time.time() - self.started_at
        failures = 0 if rc == 0 else int(self.last.get("failures", 0)) + 1
        # A failed retrain leaves last_id where it was (its batch is retried), after a growing pause.
        self.last = {"last_id": self._target_id if rc == 0 else int(self.last.get("last_id", 0)),
                     "time": time.time(), "status": "ok" if rc == 0 else f"failed ({rc})",
                     "seconds": round(took, 1), "failures": failures}
        self.retry_at = time.time() + min(RETRY_MAX_S, RETRY_BASE_S * 2 ** (failures - 1)) if failures else 0.0
        self.proc = None
        self.store.set_meta("retrain_proc", None)
        model = current_model(self.data_dir, self._bad_pointer)
        if model is not None and model != self.model:
            self.model = model
            self.last["version"] = model.get("version")
            if self.on_model is not None:
                self.on_model(model)
        registered = self._registered() if rc == 0 else None
        if registered is not None:  # the version this retrain registered, promoted or not, and why
            self.last.update(registered=registered.get("version"), promoted=bool(registered.get("promoted")),
                             promotion=registered.get("reason"))
        self.store.set_meta("retrain", self.last)
        m = (model or {}).get("metrics") or {}
        self.log("retrain_done", rc=rc, seconds=round(took, 1), model=(model or {}).get("version"),
                 val_rmse_mm=m.get("val_rmse_mm"), test_rmse_mm=m.get("test_rmse_mm"),
                 registered=self.last.get("registered"), promoted=self.last.get("promoted"), promotion=self.last.get("promotion"))

    def _registered(self) -> dict | None:
        """The registry's newest version if this retrain made it (newer than the retrain's start), else None."""
        try:
            versions = Registry(self.data_dir / "registry").versions()
        except (OSError, ValueError, RegistryError):
            return None
        return versions[-1] if versions and float(versions[-1].get("created", 0)) >= self.started_at else None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)  # training checkpoints, so it resumes next time
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.log("retrain_stopped")
        if self.proc is not None:
            self.store.set_meta("retrain_proc", None)
        self.proc = None

    def status(self) -> dict[str, Any]:
        m = self.model or {}
        return {"running": self.running, "last": self.last, "model_version": m.get("version"),
                "model_metrics": m.get("metrics", {})}
