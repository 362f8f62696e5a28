"""The dashboard server's text protocol (port 29999): one command per line, one reply line each, in the
words an e-Series controller uses (ur_rtde compares some replies verbatim, e.g. "Stopped" and
"Protective stop releasing")."""

from __future__ import annotations

from sim_drivers.ur_emulator.controller import POLYSCOPE, ROBOT_MODE, SAFETY_NAMES, SERIAL

WELCOME = "Connected: Universal Robots Dashboard Server"
_MODE_NAMES = {v: k for k, v in ROBOT_MODE.items()}
# An e-Series in local mode refuses every command that acts on the robot (queries still answer), in these
# words (quoted verbatim by the ROS and viam UR drivers' troubleshooting notes).
NOT_REMOTE = ("Command is not allowed due to safety reasons, please switch robot to Remote Control mode and "
              "reconnect to port 29999.")
_ACTIONS = ("power on", "power off", "brake release", "unlock protective stop", "play", "stop", "pause", "load ",
            "restart safety", "shutdown", "close safety popup")


def reply(ctl, line: str) -> tuple[str, bool]:
    """(reply, close the connection afterwards) for one command line; the caller holds the lock."""
    cmd = line.strip()
    low = cmd.lower()
    running = ctl.program is not None
    if not ctl.remote_control and (low in _ACTIONS or low.startswith("load ")):
        return NOT_REMOTE, False
    if low == "polyscopeversion":
        return POLYSCOPE, False
    if low == "get serial number":
        return SERIAL, False
    if low == "get robot model":
        return ctl.robot_model, False
    if low == "robotmode":
        return f"Robotmode: {_MODE_NAMES.get(ctl.robot_mode, 'UNKNOWN')}", False
    if low in ("safetymode", "safetystatus"):
        return f"{cmd[:1].upper()}{cmd[1:].lower()}: {SAFETY_NAMES.get(ctl.safety_mode, 'UNKNOWN')}", False
    if low == "programstate":  # e.g. "PAUSED rtde_control" after the pendant's Pause
        state = "STOPPED" if not running else "PAUSED" if ctl.paused else "PLAYING"
        return (f"{state} rtde_control" if running else "STOPPED <unnamed>"), False
    if low == "running":
        return f"Program running: {'true' if running else 'false'}", False
    if low == "is in remote control":
        return ("true" if ctl.remote_control else "false"), False
    if low == "get loaded program":
        return "No program loaded", False
    if low == "isprogramsaved":
        return "false <unnamed>", False
    if low == "unlock protective stop":
        return ctl.unlock(), False
    if low == "close safety popup":
        return "closing safety popup", False
    if low == "close popup":
        return "closing popup", False
    if low.startswith("popup"):
        return "showing popup", False
    if low.startswith("addtolog"):
        return "Added log message", False
    # These answer at once, whatever happens next (UR's client library waits on `robotmode` for the result):
    # power on reaches IDLE, brake release RUNNING, each after a delay; neither acts under an e-stop.
    if low == "power on":
        ctl.power_on()
        return "Powering on", False
    if low == "power off":
        ctl.power_off()
        return "Powering off", False
    if low == "brake release":
        ctl.brake_release()
        return "Brake releasing", False
    if low == "stop":
        ctl.stop_program("dashboard stop", brake=True)
        return "Stopped", False
    if low == "pause":
        if running and not ctl.paused:
            ctl.pendant("pause")
            return "Pausing program", False
        return "Failed to execute: pause", False
    if low == "play":
        if running and ctl.paused:
            ctl.pendant("play")
            return "Starting program", False
        return "Failed to execute: play", False  # no .urp programs on the emulator to start
    if low.startswith("load "):
        return f"File not found: {cmd[5:]}", False
    if low == "restart safety":
        return "Restarting safety", False
    if low == "quit":
        return "Disconnected", True
    if low == "shutdown":
        return "Shutting down", True
    return f"could not understand: '{cmd}'", False
