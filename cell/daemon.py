"""The collection daemon: runs the pick loop for hours, answers the control socket, reacts to faults.

Operator commands arrive on the control thread and are applied by the main thread between attempts, so
`stop` and `pause` always finish the attempt in progress and nothing is left half-done or held.
"""

from __future__ import annotations

import json
import os
import queue
import signal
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
from cell.store import Store
from drivers.base import DriverError, EndOfRecording, ProtectiveStop, SafetyViolation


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
        self.data_dir.mkdir(parents=True, exist_ok=True)
        os.chmod(self.data_dir, 0o700)
        self.log = JsonLog(self.data_dir / "logs" / "cell.jsonl")
        self.store = Store.open(self.data_dir, cell_id=cfg.cell.id)
        self.hw = hardware or build_hardware(cfg)
        self.loop = PickLoop(cfg, self.hw, self.store, self.log, robot=robot)
        self.retrain = RetrainScheduler(cfg, self.data_dir, self.store, self.log)
        self.retrain.on_model = self._hot_load
        self.predictor, self.model_loaded = None, None
        self.commands: queue.Queue = queue.Queue()
        self.state, self.fault = "starting", None
        self.started, self.session_picks, self.session_successes = time.time(), 0, 0
        self._stop_requested = False
        self._lock = threading.Lock()
        self._status: dict[str, Any] = {}
        self.status_line = StatusLine(status_stream)
        self._publish()

    # ------------------------------------------------------------------------- control requests
    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """Runs on the control thread: answers status itself, queues everything else."""
        cmd = req.get("cmd")
        if cmd == "status":
            with self._lock:
                return {"ok": True, **self._status}
        if cmd in ("pause", "resume", "stop", "reset-bins", "confirm-reset"):
            self.commands.put(cmd)
            return {"ok": True, "accepted": cmd, "state": self.state}
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    def _apply(self, cmd: str) -> None:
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
            "records": len(self.store) + self.loop.writer.pending,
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
            if self.state == "running":
                self._attempt()
                if self.max_picks is not None and self.session_picks >= self.max_picks:
                    self.log("max_picks", picks=self.session_picks)
                    break
            else:
                time.sleep(0.05)
            self.retrain.poll()
            self._publish()

    def _attempt(self) -> None:
        try:
            rec = self.loop.attempt()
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
            self.loop.close()
            self.store.close()
            self.log("stopped")
            self.log.close()
