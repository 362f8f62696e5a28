"""The descent's stop on the controller: ur_rtde's own control script with its contact thread replaced by a
watch of the TCP force and the seal input that stops the arm itself, whatever the host does.

Why this way. ur_rtde 1.6.5 runs one URScript program on the controller (rtde_control.script) and lets a
client replace it with a file (`RTDEControlInterface.setCustomScriptFile`: the file is sent as the control
program at once and at every later upload, with ur_rtde's own version filter and register-offset injection
applied). Its `moveUntilContact` stops on the controller's contact detection (tool_contact) but then moves back
to the first touch, which would unseat a sealed cup, and it watches no input; its asynchronous contact detection
(startContactDetection, command 62, which runs `contact_thread`) has the right shape: a thread started mid-motion.
So the custom program is ur_rtde's script, text for text (`script_client.ScriptClient.getScript()`, the
library's own copy, nothing vendored here), with only `contact_thread` replaced by the watch below, a counter
declared, and two output registers cleared where the main loop begins. Every other command behaves as ur_rtde's.

The watch (started after the descent's moveL, by startContactDetection) loops once per controller cycle until
the TCP force (|F_xyz| of get_tcp_force(), what RTDE reports as actual_TCP_force) reaches the threshold, the seal
input reads a seal, or the move thread ends; on force or seal it kills the move thread (a motion command from a
second thread while the move thread holds the arm is a runtime error: Universal_Robots_Client_Library PR #490)
and calls stopj itself. It reports on output_int_register 18 (+ offset): 1 watching, 2 stopped on force,
3 stopped on the seal, 4 the move ended without either; register 19 counts the watch's starts in this program
(the host checks that its start took). Threshold, input, polarity and deceleration are literals in the text: a
descent with other values uploads another file (URConnection.use_watch).
"""

from __future__ import annotations

from drivers.base import DriverError

WATCH_STATE_REG, WATCH_STARTS_REG = 18, 19  # output int registers (ur_rtde 1.6.5 receive reads 12-19, or 36-43)
WATCHING, BY_FORCE, BY_SEAL, MOVE_ENDED = 1, 2, 3, 4
THREAD_START, THREAD_END = "    thread contact_thread():\n", "\n    end\n"
GLOBALS_AT, LOOP_AT = "    global contact_thrd = 0\n", "# NODE_CONTROL_LOOP_BEGINS\n"
PATH_AT = "        # inject move path\n"  # ur_rtde's movePath injects the path's movels after this line of exec_move_path


def path_tool(tcp, mass: float, cog) -> str:
    """Lines for exec_move_path ahead of the injected movels: ur_rtde's movePath uploads the program again, and a new
    program has the installation's TCP and payload, so the path sets ours first (literals: the file is written anew
    when they change, URConnection.prepare_path)."""
    tcp = ",".join(repr(float(v)) for v in tcp)
    cog = ",".join(repr(float(v)) for v in cog)
    return f"        set_tcp(p[{tcp}])\n        set_payload({float(mass)!r}, [{cog}])\n"


def seal_condition(tool_input: bool, number: int, active_low: bool) -> str:
    """URScript that is True while the vacuum switch reads a seal (a digital input of the tool or the cabinet)."""
    bank = "tool" if tool_input else "standard"
    return f"get_{bank}_digital_in({int(number)}) == {'False' if active_low else 'True'}"


def analog_seal_condition(number: int, volts: float) -> str:
    """URScript that is True while the analog vacuum sensor reads at least `volts`."""
    return f"get_standard_analog_in({int(number)}) >= {float(volts)!r}"


def watch_thread(force_threshold: float, seal: str | None, deceleration: float) -> str:
    """The replacement for ur_rtde's contact_thread (see the module docstring); `seal` from seal_condition()."""
    seal_test = f"        elif {seal}:\n          why = {BY_SEAL}\n" if seal else ""
    return (
        "    # Depth by Poking (drivers/ur_script.py): the descent's stop, started by startContactDetection\n"
        + THREAD_START
        + "      descent_watch_starts = descent_watch_starts + 1\n"
        f"      write_output_integer_reg({WATCH_STATE_REG}, {WATCHING})\n"
        f"      write_output_integer_reg({WATCH_STARTS_REG}, descent_watch_starts)\n"
        f"      why = {WATCHING}\n"
        f"      while why == {WATCHING}:\n"
        "        f = get_tcp_force()\n"
        f"        if sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) >= {float(force_threshold)!r}:\n"
        f"          why = {BY_FORCE}\n"
        + seal_test
        + "        elif move_thrd == 0:\n"
        f"          why = {MOVE_ENDED}\n"
        "        else:\n"
        "          sync()\n"
        "        end\n"
        "      end\n"
        f"      write_output_integer_reg({WATCH_STATE_REG}, why)\n"
        f"      if why != {MOVE_ENDED}:\n"
        '        textmsg("descent watch: stopping, reason (2 force, 3 seal) ", why)\n'
        "        stop_async_move()\n"
        f"        stopj({float(deceleration)!r})\n"
        "      end\n"
        "      enter_critical\n"
        "      contact_thrd = 0\n"
        "      contact_step_back = why\n"
        "      exit_critical\n"
        "    end"
    )


def control_script(base: str, force_threshold: float, seal: str | None, deceleration: float, tool: str = "") -> str:
    """ur_rtde's control script body `base` (ScriptClient.getScript()) as a program with the descent watch, and
    `tool` (path_tool()) ahead of where a path's movels go."""
    for marker in (THREAD_START, GLOBALS_AT, LOOP_AT, PATH_AT):
        if base.count(marker) != 1:
            raise DriverError(f"ur_rtde's control script has {base.count(marker)} of {marker.strip()!r} (expected 1): "
                              "this ur_rtde is not the version the descent watch was written for (pin ur-rtde 1.6.5)")
    start = base.index(THREAD_START)
    end = base.index(THREAD_END, start)
    text = base[:start] + watch_thread(force_threshold, seal, deceleration) + base[end + len("\n    end"):]
    text = text.replace(GLOBALS_AT, GLOBALS_AT + "    global descent_watch_starts = 0\n").replace(PATH_AT, tool + PATH_AT)
    text = text.replace(LOOP_AT, LOOP_AT + f"        write_output_integer_reg({WATCH_STATE_REG}, 0)\n"
                                           f"        write_output_integer_reg({WATCH_STARTS_REG}, 0)\n")
    return "def rtde_control():\n" + text + ("" if text.endswith("\n") else "\n") + "end\n"


def ur_rtde_script(major: int, minor: int) -> str:
    """ur_rtde's own control script body for a controller of that software version (no connection made)."""
    try:
        import script_client
    except ImportError as exc:
        raise DriverError(f"ur_rtde's script_client is not installed ({exc}); install ur-rtde 1.6.5") from None
    return str(script_client.ScriptClient("127.0.0.1", int(major), int(minor)).getScript())

