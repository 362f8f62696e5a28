"""The emulator's sockets: RTDE (30004), dashboard (29999), script (30003), primary (30001) and its own
admin port, all on a loopback address only, plus the tick thread that advances the controller in (scaled)
real time.

ur_rtde's clients do not talk to the primary/secondary interfaces: RTDEControlInterface reads the
controller version over RTDE, uploads its script on 30003 and uses the dashboard. The primary interface is
served only for its kinematics data, which `cell arm calibration` reads as the UR ROS 2 driver's
calibration tool does. The realtime state stream a real controller also sends on 30003 is never read by
ur_rtde and is not served.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import select
import socket
import socketserver
import struct
import threading
import time
from collections import deque

from sim_drivers.ur_emulator import dashboard, primary
from sim_drivers.ur_emulator import protocol as rtde
from sim_drivers.ur_emulator.controller import VERSION, Controller

log = logging.getLogger("ur_emulator")

PORTS = {"dashboard": 29999, "primary": 30001, "script": 30003, "rtde": 30004, "admin": 30200}
TICK = 0.002  # s of wall clock between controller ticks (500 Hz, an e-Series' control rate)
MAX_FREQUENCY = 500.0
MAX_CATCH_UP_S = 0.05  # s of wall clock a late tick catches up (in 2 ms cycles)
CONTROL_HANDSHAKE = "output_int_register_0"  # in ur_rtde's control interface's output recipe only


class EmulatorError(RuntimeError):
    """The emulator cannot start (a non-loopback address, a port in use)."""


def check_loopback(host: str) -> str:
    """The address to bind; refuses anything that other machines could reach."""
    try:
        infos = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise EmulatorError(f"cannot resolve host {host!r}: {exc}") from None
    addrs = {info[4][0] for info in infos}
    bad = [a for a in addrs if not ipaddress.ip_address(a).is_loopback]
    if bad or not addrs:
        raise EmulatorError(f"refusing to serve on {host!r} ({', '.join(sorted(addrs))}): the UR emulator has no "
                            "authentication and must listen on a loopback address only (e.g. 127.0.0.1)")
    return sorted(addrs)[0]


class _Server(socketserver.ThreadingTCPServer):
    allow_reuse_address = True  # SO_REUSEADDR: a restarted emulator (or the next test) rebinds at once
    daemon_threads = True

    def __init__(self, emulator: Emulator, kind: str, addr, handler):
        self.emulator, self.kind = emulator, kind
        super().__init__(addr, handler)


class _Handler(socketserver.BaseRequestHandler):
    def setup(self) -> None:
        self.em: Emulator = self.server.emulator
        self.ctl: Controller = self.em.controller
        self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.em._track(self.server.kind, self.request, True)
        log.info("%s client connected from %s", self.server.kind, self.client_address)

    def finish(self) -> None:
        self.em._track(self.server.kind, self.request, False)
        log.info("%s client %s disconnected", self.server.kind, self.client_address)

    def lines(self):
        buf = b""
        while not self.em.stopping.is_set():
            if self.em.silent(self.server.kind):
                continue  # the cable is pulled: what the client sends waits in the socket's buffers
            try:
                data = self.request.recv(65536)
            except OSError:
                return
            if not data:
                return
            while self.em.silent(self.server.kind):
                pass  # pulled while this waited in recv: the bytes arrive once it is plugged back
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                yield line.decode("utf-8", "replace")


class DashboardHandler(_Handler):
    def handle(self) -> None:
        self.request.sendall((dashboard.WELCOME + "\n").encode())
        for line in self.lines():
            with self.ctl.lock:
                answer, close = dashboard.reply(self.ctl, line)
            log.debug("dashboard %r -> %r", line, answer)
            while self.em.silent("dashboard"):
                pass
            self.request.sendall((answer + "\n").encode())
            if close:
                return


class ScriptHandler(_Handler):
    """Collects programs (`def name():` ... `end` at column 0) and plain script lines."""

    def handle(self) -> None:
        program: list[str] | None = None
        for line in self.lines():
            if program is None:
                if line.startswith(("def ", "sec ")):
                    program = [line]
                elif line.strip():
                    self._load(line + "\n")
                continue
            program.append(line)
            if line.rstrip() == "end":
                self._load("\n".join(program) + "\n")
                program = None

    def _load(self, text: str) -> None:
        with self.ctl.lock:
            self.ctl.load_program(text)


class RTDEHandler(_Handler):
    """One RTDE client. When it disconnects or stops sending, nothing else happens: the inputs keep their
    last values and the running program carries on (a speedl keeps its speed), as on a real controller;
    only an RTDE watchdog the program set (script.py) or the force limit stops it."""

    def handle(self) -> None:
        sock, buf = self.request, bytearray()
        sock.settimeout(2.0)  # a client that stops reading is dropped, as a real controller does
        self.outputs: rtde.Recipe | None = None
        self.inputs: dict[int, rtde.Recipe] = {}
        self.started, self.period, self.next_send = False, 0.002, 0.0
        self.held: deque = deque()  # (made at, package): packages held back by the controller's receive_lag_s
        while not self.em.stopping.is_set():
            if self.em.silent("rtde"):
                self.next_send = time.monotonic()  # nothing goes out or comes in; the sockets stay open
                continue
            wait = max(0.0, self.next_send - time.monotonic()) if self.started else 0.05
            try:
                readable, _, _ = select.select([sock], [], [], wait)
                if readable:
                    data = sock.recv(65536)
                    if not data:
                        return
                    while self.em.silent("rtde"):
                        pass  # pulled meanwhile: these packets arrive once it is plugged back
                    buf += data
                    for msg_type, payload in rtde.split_messages(buf):
                        self.dispatch(msg_type, payload)
                if self.started and time.monotonic() >= self.next_send:
                    self.send_outputs()
            except (OSError, ValueError, rtde.ProtocolError) as exc:
                log.info("RTDE client %s dropped: %s", self.client_address, exc)
                return

    def send_outputs(self) -> None:
        with self.ctl.lock:
            values = {n: self.ctl.value(n) for n in self.outputs.variables}
            control = CONTROL_HANDSHAKE in self.outputs.variables
            lag = 0.0 if control else self.ctl.receive_lag_s
        now = time.monotonic()
        self.held.append((now, rtde.frame(rtde.DATA_PACKAGE, self.outputs.pack(values))))
        while self.held and self.held[0][0] <= now - lag:
            self.request.sendall(self.held.popleft()[1])
        self.next_send += self.period
        if self.next_send < now - self.period:  # fell behind: skip, as the controller does
            self.next_send = now + self.period

    def dispatch(self, msg_type: int, payload: bytes) -> None:
        reply = None
        if msg_type == rtde.REQUEST_PROTOCOL_VERSION:
            version = struct.unpack(">H", payload[:2])[0] if len(payload) >= 2 else 0
            reply = rtde.frame(msg_type, struct.pack(">B", 1 if version == 2 else 0))
        elif msg_type == rtde.GET_URCONTROL_VERSION:
            reply = rtde.frame(msg_type, struct.pack(">IIII", *VERSION))
        elif msg_type == rtde.SETUP_OUTPUTS:
            freq = struct.unpack(">d", payload[:8])[0]
            recipe = rtde.Recipe(1, rtde.names(payload[8:]), rtde.OUTPUTS)
            if recipe.valid and 0 < freq <= MAX_FREQUENCY:
                self.outputs, self.period = recipe, 1.0 / freq
            else:
                log.warning("output recipe refused: %s at %s Hz", list(zip(recipe.variables, recipe.types)), freq)
            reply = rtde.frame(msg_type, recipe.reply())
        elif msg_type == rtde.SETUP_INPUTS:
            with self.ctl.lock:
                recipe = rtde.Recipe(len(self.inputs) + 1, rtde.names(payload), rtde.INPUTS, self.ctl.input_in_use)
            if recipe.valid:
                self.inputs[recipe.id] = recipe
            reply = rtde.frame(msg_type, recipe.reply())
        elif msg_type == rtde.START:
            self.started = self.outputs is not None
            self.next_send = time.monotonic()
            reply = rtde.frame(msg_type, struct.pack(">B", int(self.started)))
        elif msg_type == rtde.PAUSE:
            self.started = False
            reply = rtde.frame(msg_type, b"\x01")
        elif msg_type == rtde.DATA_PACKAGE:
            recipe = self.inputs.get(payload[0]) if payload else None
            if recipe is None:
                log.warning("data package for unknown input recipe %s", payload[:1])
                return
            values = recipe.unpack(payload[1:])
            with self.ctl.lock:
                self.ctl.apply_inputs(values)
                # An RTDE watchdog is fed by any package carrying its variable, whatever the value; it times
                # the host, so in wall-clock time (as the hold-off), whatever the emulator's time scale.
                self.ctl.input_times.update(dict.fromkeys(values, time.monotonic()))
        elif msg_type == rtde.TEXT_MESSAGE:
            log.info("RTDE client text message: %r", payload)
        else:
            log.warning("unknown RTDE message type %d", msg_type)
        if reply is not None:
            self.request.sendall(reply)


class AdminHandler(_Handler):
    """One JSON object per line in, one per line out: the emulator's own test and camera interface."""

    def handle(self) -> None:
        for line in self.lines():
            if not line.strip():
                continue
            try:
                req = json.loads(line)
                answer, blob = self.em.admin(req)
                answer = {"ok": True, **answer}
            except Exception as exc:  # an admin error is reported to the caller, never kills the emulator
                answer, blob = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}, None
            if blob is not None:
                answer["bytes"] = len(blob)
            self.request.sendall((json.dumps(answer) + "\n").encode() + (blob or b""))


class PrimaryHandler(_Handler):
    """Port 30001: the robot state stream, for its kinematics data (ur_emulator/primary.py)."""

    def handle(self) -> None:
        while not self.em.stopping.is_set():
            if self.em.silent("primary"):
                continue
            with self.ctl.lock:
                msg = primary.state_message(self.ctl)
            try:
                self.request.sendall(msg)
            except OSError:
                return
            self.em.stopping.wait(primary.PERIOD_S)


HANDLERS = {"dashboard": DashboardHandler, "primary": PrimaryHandler, "script": ScriptHandler, "rtde": RTDEHandler,
            "admin": AdminHandler}


class Emulator:
    def __init__(self, controller: Controller, host: str = "127.0.0.1", ports: dict[str, int] | None = None,
                 time_scale: float = 1.0, admin=None):
        self.controller, self.time_scale = controller, float(time_scale)
        self.host = check_loopback(host)
        self.ports = {**PORTS, **(ports or {})}
        self.admin_commands = admin  # callable(emulator, request) -> (reply dict, bytes | None)
        self.stopping = threading.Event()
        self._servers: dict[str, tuple[_Server, threading.Thread]] = {}  # kind -> listening server
        self._threads: list[threading.Thread] = []
        self._clients: dict[str, set[socket.socket]] = {k: set() for k in HANDLERS}
        self._clients_lock = threading.Lock()
        self._listen_lock = threading.Lock()
        self._plugged = threading.Event()  # cleared while the network cable is pulled (pull_cable)
        self._plugged.set()

    def silent(self, kind: str) -> bool:
        """Is the cable pulled (for a connection of this kind: the admin port is the emulator's own)? Waits a
        little first, so a handler polling it does not spin."""
        if kind == "admin" or self._plugged.is_set():
            return False
        self._plugged.wait(0.05)
        return not self._plugged.is_set()

    def pull_cable(self, pulled: bool) -> bool:
        """A network cable pulled (or plugged back): from now on no packet goes out or comes in on the robot's
        ports, and no socket closes; the clients see silence, not a closed connection. Connections opened
        meanwhile are accepted (by the kernel) and then hear nothing. The program carries on; only its RTDE
        watchdog, which no longer hears the host, stops it."""
        (self._plugged.clear if pulled else self._plugged.set)()
        log.info("network cable %s", "pulled" if pulled else "plugged back")
        return pulled
    def _track(self, kind: str, sock: socket.socket, add: bool) -> None:
        with self._clients_lock:
            (self._clients[kind].add if add else self._clients[kind].discard)(sock)

    def _listen(self, kinds) -> None:
        with self._listen_lock:
            for kind in kinds:
                if kind in self._servers or self.stopping.is_set():
                    continue
                srv = _Server(self, kind, (self.host, self.ports[kind]), HANDLERS[kind])
                t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.1},
                                     name=f"ur-{kind}", daemon=True)
                t.start()
                self._servers[kind] = (srv, t)

    def _unlisten(self, kinds) -> None:
        with self._listen_lock:
            for kind in kinds:
                if kind in self._servers:
                    srv, t = self._servers.pop(kind)
                    srv.shutdown()
                    srv.server_close()
                    t.join(timeout=2.0)

    def start(self) -> None:
        try:
            self._listen(HANDLERS)
        except OSError as exc:
            self.stop()
            raise EmulatorError(f"cannot listen on {self.host}: {exc.strerror} (is another emulator or a "
                                f"controller already using ports {sorted(self.ports.values())}?)") from None
        t = threading.Thread(target=self._tick, name="ur-tick", daemon=True)
        t.start()
        self._threads.append(t)
        log.info("UR emulator listening on %s: %s", self.host, self.ports)

    def _tick(self) -> None:
        """The controller's cycles: a late wake-up (a loaded host) is caught up in steps of at most one 2 ms cycle
        of controller time, so that the program and its descent watch look at every cycle as a real controller's
        do; more than MAX_CATCH_UP_S of wall clock behind is dropped (the emulated arm then lags the wall clock)."""
        last = time.monotonic()
        while not self.stopping.is_set():
            now = time.monotonic()
            behind = min(now - last, MAX_CATCH_UP_S) * self.time_scale
            last = now
            while behind > 1e-9:
                dt = min(behind, TICK)
                behind -= dt
                with self.controller.lock:
                    try:
                        self.controller.step(dt)
                    except Exception as exc:  # a bug must not freeze the controller: stop, as a real one faults
                        log.exception("controller tick failed")
                        self.controller.fault(f"emulator error: {type(exc).__name__}: {exc}")
                        break
                # Between cycles the lock (and the GIL) go to the sockets: the RTDE streams send a package of this
                # cycle and inputs land, as between a controller's cycles. Held over the whole catch-up, an emulator
                # slower than its time scale (a loaded host) sent one package per 100 ms of controller time.
                time.sleep(0)
            time.sleep(max(0.0, last + TICK - time.monotonic()))

    def drop_connections(self, kinds=("rtde", "dashboard", "script"), outage: float = 0.0) -> int:
        """A network failure: close every client connection of these kinds and, for `outage` seconds,
        stop listening on their ports (connections are refused, as by an unreachable controller). The
        admin port stays up. The running program carries on, as it does on a real controller."""
        if outage > 0:
            self._unlisten(kinds)
            t = threading.Timer(outage, self._listen, args=(kinds,))
            t.daemon = True
            t.start()
        with self._clients_lock:
            socks = [s for k in kinds for s in self._clients[k]]
        for s in socks:
            with contextlib.suppress(OSError):  # already closed by the client
                s.shutdown(socket.SHUT_RDWR)
        return len(socks)

    def admin(self, req: dict):
        if self.admin_commands is None:
            raise ValueError("this emulator has no admin commands")
        return self.admin_commands(self, req)

    def stop(self) -> None:
        self.stopping.set()
        self._plugged.set()
        self._unlisten(list(self._servers))
        self.drop_connections(tuple(HANDLERS))
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
