"""The collection daemon: runs the pick loop for hours, answers the control socket, reacts to faults.

Operator commands arrive on the control thread and are applied by the main thread between attempts, so
`stop` and `pause` always finish the attempt in progress and nothing is left half-done or held.
"""

from __future__ import annotations

import contextlib
import enum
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
from cell.control import ControlServer, check_control_path
from cell.frame_capture import CameraFault
from cell.hardware import Hardware, build_hardware
from cell.loop import PickLoop
from cell.preflight import check_config
from cell.retrain import RetrainScheduler
from cell.safety import cell_geometry
from cell.throughput import store_rates
from drivers.base import (
    ArmUnreachable,
    DriverError,
    EndOfRecording,
    ProgramStopped,
    ProtectiveStop,
    SafetyViolation,
    StoppedOnController,
    VacuumFault,
)
from kinematics import build_robot
from store import Store, StoreError, is_disk_full

MIN_FREE_BYTES = 4 << 20  # room for a few frames before a disk-full pause ends
MAX_PROGRAM_STOPS = 3  # attempts in a row the controller's watchdog may end before the cell pauses
MAX_SWAPS_IN_A_ROW = 4  # bin swaps without a poke between them (each bin found empty twice): wait for a person
AWAITING_KEY = "awaiting_reset"  # store meta: the pending bin reset ({"reason", "since"}), None once confirmed


class UnsafeConfig(ValueError):
    """The config breaks a safety rule; the message lists every problem by its dotted path."""


class DaemonState(enum.StrEnum):
    """The daemon's state, as the status and the control socket's replies spell it."""

    STARTING = "starting"  # connecting the hardware, parking; commands wait for it to finish
    RUNNING = "running"  # attempting picks
    PAUSED = "paused"  # by the operator or a fault (the status's `reason` says which); `resume` leaves it
    AWAITING_RESET = "awaiting_reset"  # parked while the operator refills the pick bin; `confirm-reset` leaves it
    STOPPING = "stopping"  # projected only (`Daemon.handle`): a stop is queued; the state stays until the loop ends
    STOPPED = "stopped"  # the loop has ended, the hardware is being closed


S = DaemonState
# Every change of state the daemon makes (`Daemon._set_state` refuses any other: that is a bug). Faults
# (protective stop, camera, vacuum, safety, driver error, disk full) pause a running cell; a failed resume leaves it
# paused with the new reason; disk room again resumes a cell the full disk paused; any state ends stopped.
TRANSITIONS: dict[DaemonState, frozenset[DaemonState]] = {
    S.STARTING: frozenset({S.RUNNING, S.PAUSED, S.AWAITING_RESET, S.STOPPED}),
    S.RUNNING: frozenset({S.PAUSED, S.AWAITING_RESET, S.STOPPED}),
    S.PAUSED: frozenset({S.PAUSED, S.RUNNING, S.AWAITING_RESET, S.STOPPED}),
    S.AWAITING_RESET: frozenset({S.AWAITING_RESET, S.RUNNING, S.STOPPED}),
    S.STOPPING: frozenset(),  # never the daemon's own state
    S.STOPPED: frozenset(),
}
_ANY = frozenset(S) - {S.STOPPING, S.STOPPED}
# What an operator command does once the main thread applies it (`Daemon._apply`): the states it acts in
# and the state it leads to. In any other state it changes nothing (it is logged as ignored). `Daemon.handle`
# judges a command on the state this table projects once the commands already queued are applied.
COMMANDS: dict[str, tuple[frozenset[DaemonState], DaemonState]] = {
    "pause": (frozenset({S.RUNNING}), S.PAUSED),
    "resume": (frozenset({S.PAUSED, S.STARTING}), S.RUNNING),  # or paused again, if the arm cannot recover
    "reset-bins": (_ANY, S.AWAITING_RESET),
    "confirm-reset": (frozenset({S.AWAITING_RESET}), S.RUNNING),
    "stop": (_ANY, S.STOPPING),  # the loop ends after the attempt in progress, then STOPPED
}
del S


class IllegalTransition(RuntimeError):
    """A change of state that `TRANSITIONS` does not allow: a bug in the daemon, never an operator error."""


class JsonLog:
    """JSON lines, one event a line, flushed at once so a kill loses at most the line being written."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(path, "a", buffering=1)
        self._lock = threading.Lock()  # the main, control and model-load threads all log

    def __call__(self, event: str, **fields: Any) -> None:
        line = json.dumps({"t": round(time.time(), 3), "event": event, **fields}, default=str) + "\n"
        with self._lock:
            self.f.write(line)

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

    def say(self, text: str) -> None:
        """A line that stays (the live line, on a terminal, goes on below it)."""
        self.stream.write(("\r\033[K" if self.tty else "") + text + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")


class Daemon:
    def __init__(self, cfg: Config, data_dir: Path | None = None, max_picks: int | None = None,
                 hardware: Hardware | None = None, status_stream=sys.stderr):
        self.cfg, self.max_picks = cfg, max_picks
        self.data_dir = Path(data_dir or cfg.cell.data_dir)
        robot = build_robot(cfg.robot)
        problems = check_config(cfg, robot)
        if problems:
            raise UnsafeConfig("unsafe configuration, refusing to start:\n  " + "\n  ".join(problems))
        check_control_path(self.data_dir)  # a stray where the socket goes: refused before anything is written
        # The store first: its writer lock refuses a running daemon's directory, and it refuses a damaged
        # or foreign one, before anything here writes (the log, the mode, a sweep).
        self.store = Store.open(self.data_dir, cell_id=cfg.cell.id)
        try:
            os.chmod(self.data_dir, 0o700)
            # What calibration knows, for training (model/geometry.py): rewritten at every start, so a store
            # always holds the geometry of the config that collected its latest records.
            from model.geometry import META_KEY as GEOMETRY_KEY  # torch: not imported before it is needed

            self.store.set_meta(GEOMETRY_KEY, cell_geometry(cfg).to_meta())
            self.log = JsonLog(self.data_dir / "logs" / "cell.jsonl")
            if any(self.store.swept.values()):
                self.log("swept", **self.store.swept)
            self.hw = hardware or build_hardware(cfg, robot)  # the one robot model of this process
            self.loop = PickLoop(cfg, self.hw, self.store, self.log, robot=robot)
            self.retrain = RetrainScheduler(cfg, self.data_dir, self.store, self.log)
        except BaseException:
            self.store.close()
            raise
        self.retrain.on_model = self._hot_load
        # A bin reset pending when the last daemon ended (killed, say): a person may have hands in the bin.
        self._awaiting_at_start = self._pending_reset()
        self.predictor, self.model_loaded = None, None
        self.commands: queue.Queue = queue.Queue()
        self.state: DaemonState = DaemonState.STARTING
        self.fault: str | None = None
        self.started, self.session_picks, self.session_successes = time.time(), 0, 0
        self.cell_seconds = 0.0  # time the cell spent in attempts this session, on its own clock (Hardware.clock)
        self._stop_requested = False
        self._interrupted = False  # SIGINT: `run` returns 130
        self._said_stop_waits = False  # the stop that waits for room to write the held records, said once
        self._pending_cmds: list[str] = []  # accepted by `handle`, not yet applied by `_apply`
        self._applying: str | None = None  # the command `_apply` is carrying out, still on that list
        self._disk_full: str | None = None
        self._paused_for_disk = False
        self._recover_on_resume = False  # the program was stopped on the controller: `cell resume` restarts it
        self._program_stops = 0  # attempts in a row that the controller ended by stopping its program
        self._swaps_in_a_row = 0  # attempts in a row that found the pick bin empty and swapped
        self._lock = threading.Lock()
        self._status: dict[str, Any] = {}
        self._recent: tuple[int, dict[str, Any]] | None = None  # (the store's last id, its recent rates)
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
        if not isinstance(cmd, str) or cmd not in COMMANDS:
            return {"ok": False, "error": f"unknown command {cmd!r}"}

        def after(state: DaemonState, queued: str) -> DaemonState:  # the state once `queued` is applied
            if state == DaemonState.STOPPING:
                return state
            acts_in, leads_to = COMMANDS[queued]
            return leads_to if state in acts_in else state  # a resume may pause again: the status says so

        # Accepted, not yet applied, oldest first. `_apply` takes each off in the locked step that changes the
        # state, so the two are read here as one: a resume that failed is no longer counted as resuming.
        pending = self._pending_cmds
        with self._lock:
            queued = list(pending)
            state = DaemonState(self.state)
        if self._stop_requested or state == DaemonState.STOPPED:
            state = DaemonState.STOPPING
        elif state == DaemonState.STARTING:  # commands wait for the start-up to finish
            state = DaemonState.AWAITING_RESET if self._awaiting_at_start else DaemonState.RUNNING
        for q in queued:
            state = after(state, q)

        def noop(message: str) -> dict[str, Any]:
            return {"ok": True, "state": self.state, "message": message}

        def refuse(error: str) -> dict[str, Any]:
            return {"ok": False, "state": self.state, "error": error}

        reset = "confirm it with `cell reset-bins --confirm` once the pick bin (A) is refilled"
        if state == DaemonState.STOPPING:
            if cmd == "stop":
                return noop("the cell is already stopping")
            return refuse(f"cannot {cmd}: the cell is stopping")
        if cmd == "stop":
            held = self._records_held()
            if held:
                return refuse(f"cannot stop: the disk is full and {held} records are held in memory, not yet "
                              f"written to {self.data_dir}; free space on its disk (the cell writes them and "
                              f"resumes by itself), then `cell stop`")
        elif cmd == "pause":
            if state == DaemonState.PAUSED and self.state != DaemonState.PAUSED:
                return noop("the cell is already pausing, after the attempt in progress")
            if state == DaemonState.PAUSED:
                return noop("the cell is already paused" + (f" ({self.fault})" if self.fault else ""))
            if state == DaemonState.AWAITING_RESET:
                return refuse(f"cannot pause: the cell is awaiting a bin reset, parked already; {reset}")
        elif cmd == "resume":
            if state == DaemonState.RUNNING:
                return noop("the cell is already " +
                            ("running" if self.state == DaemonState.RUNNING else "resuming"))
            if state == DaemonState.AWAITING_RESET:
                return refuse(f"cannot resume: the cell is awaiting a bin reset; {reset}")
        elif cmd == "reset-bins":
            if state == DaemonState.AWAITING_RESET:
                return noop(f"a bin reset is already pending: {reset}")
        elif cmd == "confirm-reset":
            if state != DaemonState.AWAITING_RESET:
                return refuse(f"no bin reset is pending (the cell is {state.replace('_', ' ')}): "
                              f"request one with `cell reset-bins`")
        with self._lock:
            pending.append(cmd)  # before the queue: `_apply` may take it off as soon as it is queued
        self.commands.put(cmd)
        return {"ok": True, "accepted": cmd, "state": self.state}

    def _apply(self, cmd: str) -> None:
        """Runs on the main thread, between attempts. `handle` accepted `cmd` for the state it expected; if a
        fault changed the state since (a protective stop paused the cell, say), it is logged as ignored."""
        self._applying = cmd
        try:
            self.log("command", cmd=cmd, state=self.state)
            acts_in, leads_to = COMMANDS.get(cmd, (frozenset(), None))
            if self.state not in acts_in:
                self.log("command_ignored", cmd=cmd, state=self.state)
            elif cmd == "stop":
                self._stop_requested = True
            elif cmd == "pause":
                self._set_state(leads_to, "paused by the operator")
            elif cmd == "resume":
                self._resume()
            elif cmd == "reset-bins":
                self._await_reset("bins being reset: refill the pick bin (A), then confirm "
                                  "with `cell reset-bins --confirm`")
            elif cmd == "confirm-reset":
                if self.hw.reset_bins is not None:
                    self.loop.simulated_reset()
                else:
                    self.loop.new_episode("A")
                self._persist_awaiting(None)  # after the new episode: a kill before this awaits again
                self._set_state(leads_to, None)
        finally:  # a command that changed no state (ignored, a stop) is taken off here
            with self._lock:
                self._settle_applying()

    def _settle_applying(self) -> None:
        """Takes the command being applied off the pending list (under `_lock`, with the state it led to)."""
        if self._applying is not None:
            with contextlib.suppress(ValueError):  # queued by someone other than `handle`
                self._pending_cmds.remove(self._applying)
            self._applying = None

    def _await_reset(self, reason: str) -> None:
        """Park and await the operator's confirm, persisted first: a daemon killed meanwhile awaits it again."""
        self._persist_awaiting({"reason": reason, "since": time.time()})
        self._park()
        self._set_state(DaemonState.AWAITING_RESET, reason)

    def _pending_reset(self) -> dict[str, Any] | None:
        """The bin reset the store says is pending, or None. A record of it that cannot be read is taken as
        pending: in doubt, a person confirms before the arm moves."""
        try:
            value = self.store.get_meta_json(AWAITING_KEY)
        except ValueError:
            value = "unreadable"
        if value is None or isinstance(value, dict):
            return value
        return {"reason": f"the store's {AWAITING_KEY!r} is unreadable ({str(value)[:40]!r}): confirm the bins with "
                          "`cell reset-bins --confirm`"}

    def _persist_awaiting(self, value: dict[str, Any] | None) -> None:
        try:
            self.store.set_meta(AWAITING_KEY, value)
        except (OSError, sqlite3.OperationalError) as exc:  # a full disk: the cell still awaits, in memory
            if not is_disk_full(exc):
                raise
            self.log("awaiting_not_persisted", awaiting=value is not None, error=str(exc))

    def _records_held(self) -> int:
        """Records the full disk keeps in memory (0 once it has written them): a stop would lose them."""
        w = self.loop.writer
        return w.pending if w.disk_full is not None else 0

    def _withdrawn(self, req: dict[str, Any], late: float) -> None:
        """The control server dropped a request read past its deadline (its client said: not carried out)."""
        self.log("request_withdrawn", cmd=req.get("cmd"), late_s=round(late, 3))

    def _import_model_code(self) -> None:
        """Import torch and the model's code now, before the arm moves, where a model may ever be loaded: on the
        hot load's thread the import held the GIL for 110-180 ms, stalling a 500 Hz descent (docs/measurements.md)."""
        if self.retrain.model is None and not self.cfg.retrain.enabled:
            return  # no model now and none can come: the daemon never pays torch's import
        t0 = time.monotonic()
        import model.inference  # noqa: F401
        self.log("model_code_imported", seconds=round(time.monotonic() - t0, 2))

    def _hot_load(self, entry: dict[str, Any]) -> None:
        """Load a newly promoted model on a thread, so the loop never waits for torch. Its code is imported at start
        (`_import_model_code`) and the weights are mapped from the file the trainer wrote atomically, the network
        built without initialising it: the thread does no work that could hold the GIL through a descent's cycles."""
        # The registry's own resolution (`current_model`); a pointer naming no model file fails to load below.
        path = Path(entry.get("path") or self.data_dir / "registry")

        def load() -> None:
            try:
                from model.inference import Predictor
                self.predictor, self.model_loaded = Predictor.load(path, device="cpu", mmap=True), entry.get("version")
                self.loop.use_model(self.predictor, self.model_loaded)  # the next frame's approach, policy, empty check
                self.log("model_loaded", version=self.model_loaded, path=str(path))
            except Exception as exc:  # a bad model file must not stop the cell
                self.log("model_load_failed", version=entry.get("version"), error=str(exc))
        threading.Thread(target=load, name="model-load", daemon=True).start()

    def _resume(self) -> None:
        try:
            # A person resumes: a protective stop, or a program stopped or paused on the controller (which the driver
            # never restarts by itself), is cleared now.
            if self._recover_on_resume or self.hw.arm.is_protective_stopped():
                self.log("recover")
                self.loop.recover()  # the next motion is a joint move home, the run's first again
                self._recover_on_resume = False
            self.loop.put_down()  # a held item over a bin first: the cell does not run on with it on the cup
            self._park()
        except DriverError as exc:
            self._set_state(DaemonState.PAUSED, f"cannot resume: {exc}")
            return
        self._set_state(DaemonState.RUNNING, None)

    def _park(self) -> None:
        try:
            self.loop.park()
        except DriverError as exc:
            self.log("park_failed", error=str(exc))

    def _set_state(self, state: DaemonState, fault: str | None) -> None:
        state = self._check_transition(state)
        if state == DaemonState.PAUSED and self.loop.holding and fault and "held on the cup" not in fault:
            # a fault that stopped a carry (a protective stop, a park that could not put the item down)
            fault += (". An item is held on the cup with the vacuum on: take it off by hand, or clear the cause "
                      "and `cell resume` (the cell puts it down over a bin)")
        with self._lock:  # the state and the pending commands change together: see `handle`
            self.state, self.fault = state, fault
            self._settle_applying()
        self.log("state", state=state, reason=fault)
        self._publish(force=True)

    def _check_transition(self, to: DaemonState) -> DaemonState:
        """`to`, if `TRANSITIONS` allows it from the current state; a change it does not list is a bug."""
        frm, to = DaemonState(self.state), DaemonState(to)
        if to not in TRANSITIONS[frm]:
            raise IllegalTransition(f"daemon state {frm} -> {to} is not in cell.daemon.TRANSITIONS")
        return to

    # ------------------------------------------------------------------------------------ status
    def _recent_rates(self) -> dict[str, Any]:
        """Pokes and seals per cell-hour over the store's latest records (cell.throughput), read again only once
        the store holds a new record (the status is published every turn of the main loop)."""
        last = self.store.last_id()
        if self._recent is None or self._recent[0] != last:
            self._recent = (last, store_rates(self.store))
        return self._recent[1]

    def _publish(self, force: bool = False) -> None:
        s = self.loop.state
        hours = max(time.time() - self.started, 1e-6) / 3600
        # Cell time (simulated in sim, wall on a real cell) measures the cell; wall time also counts the host's
        # pauses and, in sim, how fast this machine simulates.
        cell_hours = self.cell_seconds / 3600
        status = {
            "state": self.state, "reason": self.fault, "cell_id": self.cfg.cell.id, "pid": os.getpid(),
            "data_dir": str(self.data_dir), "picks": self.session_picks,
            "config": str(Path(self.cfg.source).resolve()) if self.cfg.source else None,  # `cell web` draws its bins
            "records": len(self.store), "queued": self.loop.writer.pending,
            "success_rate": self.session_successes / self.session_picks if self.session_picks else 0.0,
            "picks_per_hour": self.session_picks / hours, "pick_bin": s.pick_bin, "place_bin": s.place_bin,
            "episode": s.episode, "swaps": s.swaps, "last_pick": s.last_pick, "uptime_s": time.time() - self.started,
            "retrain": self.retrain.status(), "model_loaded": self.model_loaded,
            "cell_seconds": self.cell_seconds,
            "picks_per_cell_hour": self.session_picks / cell_hours if cell_hours > 0 else 0.0,
            "seconds_per_pick_cell": self.cell_seconds / self.session_picks if self.session_picks else None,
            # Of the loop's pokes this run (timed-out descents it stored included), those the model's depth guided.
            "guided_share": s.guided / s.picks if s.picks else 0.0, "guided": s.guided, "overshoots": s.overshoots,
            "reused_share": s.reused / s.picks if s.picks else 0.0, "reused": s.reused,  # frames a miss left
            "recent": self._recent_rates(),
        }
        with self._lock:
            self._status = status
        m = status["retrain"]["model_metrics"]
        model = f" model {m['val_rmse_mm']:.1f} mm vs sensor {m.get('val_sensor_rmse_mm', float('nan')):.1f} mm (val)" \
            if "val_rmse_mm" in m else ""
        guided = f", guided {status['guided_share']:.0%}" if self.model_loaded is not None else ""
        self.status_line.show(
            f"[{self.state}] picks {self.session_picks} ({status['success_rate']:.0%} ok, "
            f"{status['picks_per_cell_hour']:.0f}/cell-h, wall {status['picks_per_hour']:.0f}/h{guided}) "
            f"pick bin {s.pick_bin} episode {s.episode} swaps {s.swaps}"
            f"{' training' if self.retrain.running else ''}{model}{' - ' + self.fault if self.fault else ''}",
            force)

    # -------------------------------------------------------------------------------------- run
    def run(self) -> int:
        """The loop until a stop, a signal or --max-picks; 130 after SIGINT, else 0."""
        main = threading.current_thread() is threading.main_thread()  # tests run daemons on threads
        # The handlers first: from here on a signal is a graceful stop, whenever it comes.
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM, signal.SIGINT)} if main else {}
        try:
            server = ControlServer(self.data_dir, self.handle, on_withdrawn=self._withdrawn).start()
            try:
                self._import_model_code()
                self.hw.connect()
                self.log("start", config=str(self.cfg.source), records=len(self.store), pid=os.getpid())
                if self.loop.labels.note:  # an old config: said once, in the log and to the person
                    self.log("note", note=self.loop.labels.note)
                    print(f"note: {self.loop.labels.note}", file=sys.stderr)
                if self.retrain.model is not None:
                    self._hot_load(self.retrain.model)
                awaiting = self._awaiting_at_start
                if awaiting:  # a person may be at the bins: no motion at all until they confirm (the last daemon
                    # parked before it awaited; the first attempt after the confirm moves home first, as after a start)
                    self.log("awaiting_reset_resumed", since=awaiting.get("since"))
                    self._set_state(DaemonState.AWAITING_RESET,
                                    f"restarted while awaiting a bin reset: {awaiting.get('reason')}")
                else:
                    if self.hw.reset_bins is not None:
                        self.loop.simulated_reset()  # a fresh simulated world is a fresh bin fill
                    self._park()
                    self._set_state(DaemonState.RUNNING, None)
                self._main()
            finally:
                self._shutdown(server)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return 130 if self._interrupted else 0

    def _on_signal(self, signum, frame) -> None:
        self._stop_requested = True
        self._interrupted = self._interrupted or signum == signal.SIGINT

    def _main(self) -> None:
        while True:
            while not self.commands.empty():
                self._apply(self.commands.get())
            if self._stop_requested and not self._stop_waits_for_room():
                break
            self._watch_disk()
            if self.state == DaemonState.RUNNING and not self._stop_requested:
                self._attempt()
                if self.max_picks is not None and self.session_picks >= self.max_picks:
                    self.log("max_picks", picks=self.session_picks)
                    self._stop_requested = True
            else:
                time.sleep(0.05)
            self.retrain.poll()
            self._publish()

    def _stop_waits_for_room(self) -> bool:
        """A stop (a signal, --max-picks, one accepted before the disk filled) waits while the full disk holds
        records in memory: stopping then would lose them. Said once, on stderr and in the log."""
        held = self._records_held()
        if held and not self._said_stop_waits:
            self._said_stop_waits = True
            self.log("stop_waits_for_room", records=held)
            self.status_line.say(f"[{self.state}] stopping once the {held} records held in memory are written: the "
                                 f"disk of {self.data_dir} is full; free space on it (a kill -9 would lose them)")
        return bool(held)

    def _watch_disk(self) -> None:
        """Pause while the store's disk is full (the writer keeps the record that hit it and retries);
        resume by itself once it has written it and there is room again."""
        full = self.loop.writer.disk_full or self._disk_full
        if full and self.state == DaemonState.RUNNING:
            self._set_state(DaemonState.PAUSED, f"disk full: {full}. Free space on {self.data_dir}'s disk; "
                                                f"the cell resumes by itself")
            self._paused_for_disk = True
        elif self._paused_for_disk and not self.loop.writer.disk_full:
            if shutil.disk_usage(self.data_dir).free >= MIN_FREE_BYTES:
                self._disk_full, self._paused_for_disk = None, False
                if self.state == DaemonState.PAUSED:
                    self._set_state(DaemonState.RUNNING, None)

    def _timed_attempt(self) -> dict[str, Any] | None:
        """The loop's attempt, its time on the cell's clock added to the session's, whether it ends well or not."""
        t0 = self.hw.clock()
        try:
            return self.loop.attempt()
        finally:
            self.cell_seconds += max(self.hw.clock() - t0, 0.0)

    def _attempt(self) -> None:
        try:
            rec = self._timed_attempt()
        except EndOfRecording as exc:  # a replayed cell has nothing more to do
            self.log("end_of_recording", error=str(exc))
            self._stop_requested = True
            return
        except ProtectiveStop as exc:
            self._set_state(DaemonState.PAUSED, f"protective stop: {exc}. Clear the cause, then `cell resume`")
            return
        except CameraFault as exc:
            self._set_state(DaemonState.PAUSED, f"camera: {exc}. Check the camera, then `cell resume`")
            return
        except VacuumFault as exc:  # the arm waits at travel height over a bin, where a person can see the cup
            self._set_state(DaemonState.PAUSED, f"vacuum: {exc}")
            return
        except SafetyViolation as exc:
            self._park()
            self._set_state(DaemonState.PAUSED, f"safety: {exc}")
            return
        except StoppedOnController as exc:  # a person's Stop or Pause: the arm stays where it is, a person decides
            self._recover_on_resume = True
            self._set_state(DaemonState.PAUSED, f"{exc}. Make the cell safe, then `cell resume`")
            return
        except ArmUnreachable as exc:  # no motion can arrive: the controller's watchdog and travel limit hold the arm
            self._set_state(DaemonState.PAUSED, f"connection lost: {exc}. Check the network, then `cell resume`")
            return
        except ProgramStopped as exc:  # a stalled host: the controller stopped the arm, the next motion restarts
            self._program_stops += 1
            self.log("program_stopped", error=str(exc), in_a_row=self._program_stops)
            if self._program_stops >= MAX_PROGRAM_STOPS:
                self._park()
                self._set_state(DaemonState.PAUSED, f"driver error: the controller stopped the motion program "
                                                    f"{self._program_stops} times in a row ({exc}); is this host "
                                                    "overloaded? then `cell resume`")
                return
            try:
                self.loop.recover()  # program restarted; the next motion is a run's first again: up, then home
            except ProtectiveStop as again:  # the program ended in a protective stop after all
                self._set_state(DaemonState.PAUSED, f"protective stop: {again}. Clear the cause, then `cell resume`")
            except DriverError as again:
                self._set_state(DaemonState.PAUSED, f"driver error: {type(again).__name__}: {again}")
            return
        except DriverError as exc:
            self._park()
            self._set_state(DaemonState.PAUSED, f"driver error: {type(exc).__name__}: {exc}")
            return
        # After the drivers' errors: Disconnected is a ConnectionError, an OSError, and must not be taken for a disk's.
        except (OSError, sqlite3.OperationalError) as exc:  # the loop's own bookkeeping on a full disk
            if not is_disk_full(exc):
                raise
            self._disk_full = str(exc)
            return
        self._program_stops = 0
        if rec is not None:
            self._swaps_in_a_row = 0
            self.session_picks += 1
            self.session_successes += rec["y"]
            return
        self._swaps_in_a_row += 1
        if self._swaps_in_a_row >= MAX_SWAPS_IN_A_ROW:  # both bins look empty: swapping on would spin for ever
            self._swaps_in_a_row = 0
            self._await_reset(f"both bins look empty ({MAX_SWAPS_IN_A_ROW} bin swaps in a row without a poke, "
                              f"empty_bin.detection {self.cfg.empty_bin.detection}, empty_bin.source "
                              f"{self.cfg.empty_bin.source}): refill the pick bin (A), then confirm with "
                              "`cell reset-bins --confirm`")

    def _shutdown(self, server: ControlServer) -> None:
        self.log("stopping", picks=self.session_picks)
        try:
            self._park()
        finally:
            self.retrain.stop()
            self.state = self._check_transition(DaemonState.STOPPED)  # the log says "stopped" once all is closed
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
