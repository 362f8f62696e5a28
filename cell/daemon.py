"""The collection daemon: runs the pick loop for hours, answers the control socket, reacts to faults.

Operator commands arrive on the control thread and are applied by the main thread between attempts, so
`stop` and `pause` always finish the attempt in progress and nothing is left half-done or held.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import sqlite3
import sys
import threading
import time
from pathlib import Path
from typing import Any

from cell.config import Config
from cell.control import ControlServer
from cell.hardware import Hardware, build_hardware
from cell.loop import CameraFault, PickLoop, build_robot
from cell.retrain import RetrainScheduler
from cell.safety import check_config
from cell.store import Store, StoreError, is_disk_full
from drivers.base import DriverError, EndOfRecording, ProtectiveStop, SafetyViolation


MIN_FREE_BYTES = 4 << 20  # room for a few frames before a disk-full pause ends


class UnsafeConfig(ValueError):
    """The config breaks a safety rule; the message lists every problem by its dotted path."""


class JsonLog:
    """JSON lines, one event a line, flushed at once so a kill loses at most the line being written."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(path, "a", buffering=1)

    def __call__(self, event: str, **fields: Any) -> None:
        self.f.write(json.dumps({"t": round(time.time(), 3), "event": event, **fields}, default=str) + "\n")

    def close(self) -> None:
        self.f.close()


class StatusLine:
    """A live status line on a terminal; on a pipe, a plain line every `every` seconds."""

    def __init__(self, stream=sys.stderr, every: float = 30.0):
        self.stream, self.tty, self.every, self.last = stream, stream.isatty(), every, 0.0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r\033[K" + text)
            self.stream.flush()
        elif force or now - self.last >= self.every:
            self.stream.write(text + "\n")
            self.stream.flush()
            self.last = now

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")


class Daemon:
    def __init__(self, cfg: Config, data_dir: Path | None = None, max_picks: int | None = None,
                 hardware: Hardware | None = None, status_stream=sys.stderr):
        self.cfg, self.max_picks = cfg, max_picks
        self.data_dir = Path(data_dir or cfg.cell.data_dir)
        robot = build_robot(cfg)
        problems = check_config(cfg, robot)
        if problems:
            raise UnsafeConfig("unsafe configuration, refusing to start:\n  " + "\n  ".join(problems))
        # The store first: its writer lock refuses a running daemon's directory, and it refuses a damaged
        # or foreign one, before anything here writes (the log, the mode, a sweep).
        self.store = Store.open(self.data_dir, cell_id=cfg.cell.id)
        try:
            os.chmod(self.data_dir, 0o700)
            self.log = JsonLog(self.data_dir / "logs" / "cell.jsonl")
            if any(self.store.swept.values()):
                self.log("swept", **self.store.swept)
            self.hw = hardware or build_hardware(cfg)
            self.loop = PickLoop(cfg, self.hw, self.store, self.log, robot=robot)
            self.retrain = RetrainScheduler(cfg, self.data_dir, self.store, self.log)
        except BaseException:
            self.store.close()
            raise
        self.retrain.on_model = self._hot_load
        self.predictor, self.model_loaded = None, None
        self.commands: queue.Queue = queue.Queue()
        self.state, self.fault = "starting", None
        self.started, self.session_picks, self.session_successes = time.time(), 0, 0
        self._stop_requested = False
        self._pending_cmds: list[str] = []  # accepted by `handle`, not yet applied by `_apply`
        self._disk_full: str | None = None
        self._paused_for_disk = False
        self._lock = threading.Lock()
        self._status: dict[str, Any] = {}
        self.status_line = StatusLine(status_stream)
        self._publish()

    # ------------------------------------------------------------------------- control requests
    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """Runs on the control thread (one request at a time): answers status itself and queues the other
        commands for the main thread, which applies them between attempts. A command is judged here, on the
        state the cell will be in once the commands already queued are applied: one that would change
        nothing is answered with a message, one that cannot be obeyed with `ok: false` and what to do."""
        if not isinstance(req, dict):
            return {"ok": False, "error": 'bad request: expected a JSON object such as {"cmd": "status"}'}
        cmd = req.get("cmd")
        if cmd == "status":
            with self._lock:
                return {"ok": True, **self._status}
        if not isinstance(cmd, str) or cmd not in ("pause", "resume", "stop", "reset-bins", "confirm-reset"):
            return {"ok": False, "error": f"unknown command {cmd!r}"}

        def after(state: str, queued: str) -> str:  # the state once `queued` is applied (see `_apply`)
            if state == "stopping" or queued == "stop":
                return "stopping"
            if queued == "pause" and state == "running":
                return "paused"
            if queued == "resume" and state == "paused":
                return "running"  # or paused again, if the arm cannot recover: the status says so
            if queued == "reset-bins":
                return "awaiting_reset"
            if queued == "confirm-reset" and state == "awaiting_reset":
                return "running"
            return state

        # Accepted, not yet applied, oldest first; `_apply` takes each off once the state has changed. The
        # list is read before the state, so a command applied in between counts twice, which `after` allows.
        pending = self._pending_cmds
        queued = list(pending)
        state = "stopping" if self._stop_requested or self.state == "stopped" else self.state
        state = "running" if state == "starting" else state  # commands wait for the start-up to finish
        for q in queued:
            state = after(state, q)

        def noop(message: str) -> dict[str, Any]:
            return {"ok": True, "state": self.state, "message": message}

        def refuse(error: str) -> dict[str, Any]:
            return {"ok": False, "state": self.state, "error": error}

        reset = "confirm it with `cell reset-bins --confirm` once the pick bin (A) is refilled"
        if state == "stopping":
            if cmd == "stop":
                return noop("the cell is already stopping")
            return refuse(f"cannot {cmd}: the cell is stopping")
        if cmd == "pause":
            if state == "paused" and self.state != "paused":
                return noop("the cell is already pausing, after the attempt in progress")
            if state == "paused":
                return noop("the cell is already paused" + (f" ({self.fault})" if self.fault else ""))
            if state == "awaiting_reset":
                return refuse(f"cannot pause: the cell is awaiting a bin reset, parked already; {reset}")
        elif cmd == "resume":
            if state == "running":
                return noop("the cell is already " + ("running" if self.state == "running" else "resuming"))
            if state == "awaiting_reset":
                return refuse(f"cannot resume: the cell is awaiting a bin reset; {reset}")
        elif cmd == "reset-bins":
            if state == "awaiting_reset":
                return noop(f"a bin reset is already pending: {reset}")
        elif cmd == "confirm-reset":
            if state != "awaiting_reset":
                return refuse(f"no bin reset is pending (the cell is {state.replace('_', ' ')}): "
                              f"request one with `cell reset-bins`")
        pending.append(cmd)  # before the queue: `_apply` may take it off as soon as it is queued
        self.commands.put(cmd)
        return {"ok": True, "accepted": cmd, "state": self.state}

    def _apply(self, cmd: str) -> None:
        """Runs on the main thread, between attempts. `handle` accepted `cmd` for the state it expected; if a
        fault changed the state since (a protective stop paused the cell, say), it is logged as ignored."""
        try:
            self.log("command", cmd=cmd, state=self.state)
            if cmd == "stop":
                self._stop_requested = True
            elif cmd == "pause" and self.state == "running":
                self._set_state("paused", "paused by the operator")
            elif cmd == "resume" and self.state in ("paused", "starting"):
                self._resume()
            elif cmd == "reset-bins":
                self._park()
                self._set_state("awaiting_reset", "bins being reset: refill the pick bin (A), then confirm "
                                                  "with `cell reset-bins --confirm`")
            elif cmd == "confirm-reset" and self.state == "awaiting_reset":
                if self.hw.reset_bins is not None:
                    self.loop.simulated_reset()
                else:
                    self.loop.new_episode("A")
                self._set_state("running", None)
            else:
                self.log("command_ignored", cmd=cmd, state=self.state)
        finally:  # after the state change, never before: see `handle`
            try:
                self._pending_cmds.remove(cmd)
            except ValueError:  # queued by someone other than `handle`
                pass

    def _hot_load(self, entry: dict[str, Any]) -> None:
        """Load a newly promoted model on a thread, so the loop never waits for torch."""
        path = self.data_dir / "registry" / entry.get("model", "")

        def load() -> None:
            try:
                from model.inference import Predictor
                self.predictor, self.model_loaded = Predictor.load(path, device="cpu"), entry.get("version")
                self.log("model_loaded", version=self.model_loaded, path=str(path))
            except Exception as exc:  # a bad model file must not stop the cell
                self.log("model_load_failed", version=entry.get("version"), error=str(exc))
        threading.Thread(target=load, name="model-load", daemon=True).start()

    def _resume(self) -> None:
        try:
            if self.hw.arm.is_protective_stopped():
                self.log("recover")
                self.hw.arm.recover()
            self._park()
        except DriverError as exc:
            self._set_state("paused", f"cannot resume: {exc}")
            return
        self._set_state("running", None)

    def _park(self) -> None:
        try:
            self.loop.park()
        except DriverError as exc:
            self.log("park_failed", error=str(exc))

    def _set_state(self, state: str, fault: str | None) -> None:
        self.state, self.fault = state, fault
        self.log("state", state=state, reason=fault)
        self._publish(force=True)

    # ------------------------------------------------------------------------------------ status
    def _publish(self, force: bool = False) -> None:
        s = self.loop.state
        hours = max(time.time() - self.started, 1e-6) / 3600
        status = {
            "state": self.state, "reason": self.fault, "cell_id": self.cfg.cell.id, "pid": os.getpid(),
            "data_dir": str(self.data_dir), "picks": self.session_picks,
            "records": len(self.store), "queued": self.loop.writer.pending,
            "success_rate": self.session_successes / self.session_picks if self.session_picks else 0.0,
            "picks_per_hour": self.session_picks / hours, "pick_bin": s.pick_bin, "place_bin": s.place_bin,
            "episode": s.episode, "swaps": s.swaps, "last_pick": s.last_pick, "uptime_s": time.time() - self.started,
            "retrain": self.retrain.status(), "model_loaded": self.model_loaded,
        }
        with self._lock:
            self._status = status
        m = status["retrain"]["model_metrics"]
        model = f" model {m['test_rmse_mm']:.1f} mm vs sensor {m.get('sensor_rmse_mm', float('nan')):.1f} mm" \
            if "test_rmse_mm" in m else ""
        self.status_line.show(
            f"[{self.state}] picks {self.session_picks} ({status['success_rate']:.0%} ok, "
            f"{status['picks_per_hour']:.0f}/h) pick bin {s.pick_bin} episode {s.episode} swaps {s.swaps}"
            f"{' training' if self.retrain.running else ''}{model}{' - ' + self.fault if self.fault else ''}",
            force)

    # -------------------------------------------------------------------------------------- run
    def run(self) -> int:
        server = ControlServer(self.data_dir, self.handle).start()
        main = threading.current_thread() is threading.main_thread()  # tests run daemons on threads
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM, signal.SIGINT)} if main else {}
        try:
            self.hw.connect()
            self.log("start", config=str(self.cfg.source), records=len(self.store), pid=os.getpid())
            if self.retrain.model is not None:
                self._hot_load(self.retrain.model)
            if self.hw.reset_bins is not None:
                self.loop.simulated_reset()  # a fresh simulated world is a fresh bin fill
            self._park()
            self._set_state("running", None)
            self._main()
        finally:
            self._shutdown(server)
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return 0

    def _on_signal(self, signum, frame) -> None:
        self._stop_requested = True

    def _main(self) -> None:
        while not self._stop_requested:
            while not self.commands.empty():
                self._apply(self.commands.get())
            if self._stop_requested:
                break
            self._watch_disk()
            if self.state == "running":
                self._attempt()
                if self.max_picks is not None and self.session_picks >= self.max_picks:
                    self.log("max_picks", picks=self.session_picks)
                    break
            else:
                time.sleep(0.05)
            self.retrain.poll()
            self._publish()

    def _watch_disk(self) -> None:
        """Pause while the store's disk is full (the writer keeps the record that hit it and retries);
        resume by itself once it has written it and there is room again."""
        full = self.loop.writer.disk_full or self._disk_full
        if full and self.state == "running":
            self._set_state("paused", f"disk full: {full}. Free space on {self.data_dir}'s disk; "
                                      f"the cell resumes by itself")
            self._paused_for_disk = True
        elif self._paused_for_disk and not self.loop.writer.disk_full:
            if shutil.disk_usage(self.data_dir).free >= MIN_FREE_BYTES:
                self._disk_full, self._paused_for_disk = None, False
                if self.state == "paused":
                    self._set_state("running", None)

    def _attempt(self) -> None:
        try:
            rec = self.loop.attempt()
        except (OSError, sqlite3.OperationalError) as exc:  # the loop's own bookkeeping on a full disk
            if not is_disk_full(exc):
                raise
            self._disk_full = str(exc)
            return
        except EndOfRecording as exc:  # a replayed cell has nothing more to do
            self.log("end_of_recording", error=str(exc))
            self._stop_requested = True
            return
        except ProtectiveStop as exc:
            self._set_state("paused", f"protective stop: {exc}. Clear the cause, then `cell resume`")
            return
        except CameraFault as exc:
            self._set_state("paused", f"camera: {exc}. Check the camera, then `cell resume`")
            return
        except SafetyViolation as exc:
            self._park()
            self._set_state("paused", f"safety: {exc}")
            return
        except DriverError as exc:
            self._park()
            self._set_state("paused", f"driver error: {type(exc).__name__}: {exc}")
            return
        if rec is not None:
            self.session_picks += 1
            self.session_successes += rec["y"]

    def _shutdown(self, server: ControlServer) -> None:
        self.log("stopping", picks=self.session_picks)
        try:
            self._park()
        finally:
            self.retrain.stop()
            self.state = "stopped"
            self._publish(force=True)
            self.status_line.end()
            server.close()
            self.hw.close()
            try:
                self.loop.close()  # waits for the writer; on a disk still full, says what it could not keep
            except StoreError as exc:
                self.log("store_close_failed", error=str(exc))
                raise
            finally:
                self.store.close()
                self.log("stopped")
                self.log.close()
