"""The UR emulator's pieces in-process (no sockets, no ur_rtde): RTDE framing, ur_rtde's register command
protocol, the dashboard's hold-off, IO masks, the suction contact model; and the driver's pose helpers."""

import struct
import threading
import time

import numpy as np
import pytest

from drivers.base import SafetyViolation
from drivers.ur_connection import matrix_to_pose, pose_to_matrix
from kinematics import load_robot, matrix_to_rotvec, pose_from_xyz_rotvec
from sim_drivers.ur_emulator import dashboard
from sim_drivers.ur_emulator import protocol as rtde
from sim_drivers.ur_emulator.arm import EmulatedArm
from sim_drivers.ur_emulator.contact import FlatWorld
from sim_drivers.ur_emulator.controller import Controller, VacuumWiring
from sim_drivers.ur_emulator.script import DONE, READY
from sim_drivers.ur_emulator.server import MAX_CATCH_UP_S, Emulator, EmulatorError, check_loopback
from sim_drivers.ur_emulator.testing import other_addresses

TOOL = [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]
SCRIPT = ("def rtde_control():\n    global reg_offset_int = # int register offset\n0\n    rtde_cmd()\n"
          "    signal_ready()\nend\n")


def test_an_input_recipe_unpacks_what_it_packs():
    r = rtde.Recipe(3, rtde.names(b"input_int_register_0,input_double_register_5,tool_digital_output,"), rtde.INPUTS)
    assert r.valid and r.types == ["INT32", "DOUBLE", "UINT8"]
    body = r.pack({"input_int_register_0": -7, "input_double_register_5": 0.25, "tool_digital_output": 3})
    assert body[0] == 3 and r.unpack(body[1:]) == {"input_int_register_0": -7, "input_double_register_5": 0.25,
                                                   "tool_digital_output": 3}
    with pytest.raises(rtde.ProtocolError):
        r.unpack(body[1:-1])


def test_an_output_recipe_flags_unknown_names_not_found():
    out = rtde.Recipe(1, ["actual_q", "robot_mode", "no_such_thing"], rtde.OUTPUTS)
    assert not out.valid and out.reply() == b"\x00VECTOR6D,INT32,NOT_FOUND"


def test_split_messages_keeps_a_partial_tail():
    msg = rtde.frame(rtde.GET_URCONTROL_VERSION) + rtde.frame(rtde.SETUP_INPUTS, b"a,b")
    buf = bytearray(msg + msg[:2])
    assert rtde.split_messages(buf) == [(rtde.GET_URCONTROL_VERSION, b""), (rtde.SETUP_INPUTS, b"a,b")]
    assert bytes(buf) == msg[:2]
    buf += msg[2:3]
    assert rtde.split_messages(buf) == [(rtde.GET_URCONTROL_VERSION, b"")] and not buf
    with pytest.raises(rtde.ProtocolError):
        rtde.split_messages(bytearray(struct.pack(">HB", 1, 86)))


def test_check_loopback_refuses_addresses_other_machines_reach():
    assert check_loopback("127.0.0.1") == "127.0.0.1"
    assert check_loopback("localhost").startswith("127.")
    for host in ["0.0.0.0", *other_addresses()]:
        with pytest.raises(EmulatorError, match="loopback"):
            check_loopback(host)


def test_pose_conversion_matches_kinematics():
    rng = np.random.default_rng(3)
    rotvecs = [rng.normal(size=3) for _ in range(50)] + [np.zeros(3), [np.pi, 0, 0], [0, 2.2214, 2.2214]]
    for rv in rotvecs:
        T = pose_from_xyz_rotvec(rng.uniform(-1, 1, 3), rv)
        p = matrix_to_pose(T)
        np.testing.assert_allclose(pose_to_matrix(p), T, atol=1e-9)
        np.testing.assert_allclose(pose_to_matrix(p)[:3, :3], pose_from_xyz_rotvec(p[:3], p[3:])[:3, :3], atol=1e-9)


def test_pose_conversion_refuses_a_non_finite_or_non_rigid_matrix():
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(SafetyViolation, match="finite"):
        matrix_to_pose(bad)
    with pytest.raises(SafetyViolation, match="rigid"):
        matrix_to_pose(np.diag([2.0, 1.0, 1.0, 1.0]))


# ------------------------------------------------------------------------------ in-process controller
def controller(boxes=(), wiring=VacuumWiring(), holdoff=5.0, force_limit=150.0):
    world = FlatWorld.from_spec({"floor_z": 0.0, "boxes": list(boxes)})
    ctl = Controller(EmulatedArm(world=world), wiring, holdoff=holdoff, force_limit=force_limit)
    ctl.arm.set_tcp(TOOL)
    ctl.step(1e-4)
    return ctl


def run_command(ctl, cmd, doubles=(), ints=(), max_ticks=5000):
    """What RTDEControlInterface.sendCommand does: wait for ready, write, wait for done, clear."""
    assert ctl.out_int[0] == READY
    ctl.apply_inputs({"input_int_register_0": cmd, **{f"input_double_register_{i}": v for i, v in enumerate(doubles)},
                      **{f"input_int_register_{i + 1}": v for i, v in enumerate(ints)}})
    for _ in range(max_ticks):
        ctl.step(0.002)
        if ctl.out_int[0] == DONE:
            break
    else:
        raise AssertionError(f"command {cmd} never signalled done")
    ctl.apply_inputs({"input_int_register_0": 0})
    ctl.step(0.002)
    assert ctl.out_int[0] == READY


def test_control_script_register_protocol_moves_the_arm():
    ctl = controller()
    ctl.load_program(SCRIPT)
    assert ctl.program is not None and ctl.out_int[0] == READY and ctl.runtime_state == 2
    T = ctl.arm.tcp()
    target = T.copy()
    target[:3, 3] += [0.05, -0.03, -0.04]
    pose = [*target[:3, 3], *matrix_to_rotvec(target[:3, :3])]
    run_command(ctl, 3, pose + [0.25, 1.2], [0])  # movel
    np.testing.assert_allclose(ctl.arm.tcp()[:3, 3], target[:3, 3], atol=1e-6)
    q1 = ctl.arm.q + [0.1, -0.05, 0.05, 0.0, 0.0, 0.2]
    run_command(ctl, 1, list(q1) + [1.0, 1.4], [0])  # movej
    np.testing.assert_allclose(ctl.arm.q, q1, atol=1e-9)
    # speedl is a realtime command: processed every tick, ready at once, the arm keeps moving
    z0 = ctl.arm.tcp()[2, 3]
    ctl.apply_inputs({"input_int_register_0": 10, **{f"input_double_register_{i}": v for i, v in
                                                     enumerate([0, 0, -0.05, 0, 0, 0, 2.0, 0.0])}})
    for _ in range(250):
        ctl.step(0.002)
    assert ctl.out_int[0] == READY
    assert z0 - ctl.arm.tcp()[2, 3] == pytest.approx(0.05 * 0.5 - 0.05 ** 2 / 4, abs=1e-3)
    run_command(ctl, 15, [10.0])  # speed_stop
    assert np.max(np.abs(ctl.arm.qd)) < 1e-9
    run_command(ctl, 29, [0, 0, 0.1, 0, 0, 0])  # set_tcp
    assert ctl.arm.tcp_offset[2] == 0.1
    ctl.apply_inputs({"input_int_register_0": 255})
    ctl.step(0.002)
    assert ctl.program is None and ctl.runtime_state == 1


def test_a_protective_stop_refuses_programs_until_unlocked_after_its_holdoff():
    ctl = controller(holdoff=0.2)
    ctl.load_program(SCRIPT)
    ctl.protective_stop("test")
    assert ctl.program is None and ctl.safety_mode == 3
    assert dashboard.reply(ctl, "safetystatus")[0] == "Safetystatus: PROTECTIVE_STOP"
    assert dashboard.reply(ctl, "unlock protective stop")[0].startswith("Cannot unlock protective stop")
    ctl.load_program(SCRIPT)
    assert ctl.program is None  # a stopped robot runs nothing
    import time
    time.sleep(0.25)
    assert dashboard.reply(ctl, "unlock protective stop")[0] == "Protective stop releasing"
    assert ctl.safety_mode == 1
    assert dashboard.reply(ctl, "PolyscopeVersion")[0].startswith("URSoftware 5.")
    assert dashboard.reply(ctl, "stop")[0] == "Stopped"
    assert dashboard.reply(ctl, "frobnicate")[0] == "could not understand: 'frobnicate'"


def test_io_masks_select_the_outputs_they_drive():
    ctl = controller()
    ctl.apply_inputs({"tool_digital_output_mask": 0b10, "tool_digital_output": 0b11})
    ctl.apply_inputs({"standard_digital_output_mask": 0b100, "standard_digital_output": 0b100})
    ctl.apply_inputs({"standard_digital_output_mask": 0b1, "standard_digital_output": 0})
    ctl.step(0.002)
    assert ctl.tool_do == 0b10 and ctl.std_do == 0b100
    assert ctl.value("actual_digital_output_bits") == 0b100 | 0b10 << 16
    ctl.apply_inputs({"standard_analog_output_mask": 2, "standard_analog_output_type": 1,
                      "standard_analog_output_0": 0.7, "standard_analog_output_1": 0.3})
    assert ctl.analog_out == [0.0, 0.3]


@pytest.mark.parametrize("tool_io", [True, False])
def test_vacuum_seals_on_a_box_top_not_on_the_floor(tool_io):
    box = {"name": "b", "center": [0.45, 0.0], "size": [0.1, 0.1, 0.05]}
    w = VacuumWiring(valve_output=1, tool_output=tool_io, vacuum_input=1, tool_input=tool_io, analog_input=0)
    for x, top, seals in ((0.45, 0.05, True), (0.30, 0.0, False)):
        ctl = controller([box], w)
        ctl.apply_inputs({("tool" if tool_io else "standard") + "_digital_output_mask": 2,
                          ("tool" if tool_io else "standard") + "_digital_output": 2})
        arm = ctl.arm
        T = arm.tcp()
        T[:3, 3] = [x, 0.0, top + 0.01]
        arm.q = arm.ik(T)
        for _ in range(200):  # press down 1 mm per tick to 6 mm into the surface
            if T[2, 3] > top - 0.006:
                T[2, 3] -= 0.0005
                arm.q = arm.ik(T)
            ctl.step(0.002)
        bits = ctl.value("actual_digital_input_bits")
        di = bool(bits >> (1 + (16 if tool_io else 0)) & 1)
        assert di == seals and (arm.vacuum > 0.6) == seals
        assert ctl.analog_in[0] == pytest.approx(arm.vacuum * 10.0)
        assert arm.force[2] == pytest.approx(1250 * 0.004 + 20000 * 0.002, rel=0.05)
        assert (arm.world.carried() == "b") == seals


def test_force_over_the_limit_is_a_protective_stop():
    ctl = controller(force_limit=50.0)
    ctl.load_program(SCRIPT)
    T = ctl.arm.tcp()
    T[:3, 3] = [0.4, 0.1, -0.01]  # 10 mm into the floor: 5 N of cup + 120 N of floor
    ctl.arm.q = ctl.arm.ik(T)
    ctl.step(0.002)
    assert ctl.safety_mode == 3 and ctl.program is None
    assert ctl.arm.force[2] <= 25.0  # the arm sprang back
    assert ctl.value("safety_status_bits") & 0b100


def test_robot_model_matches_kinematics():
    ctl = controller()
    robot = load_robot("ur5e", tool_offset=TOOL)
    np.testing.assert_allclose(ctl.arm.tcp(), robot.fk(ctl.arm.q), atol=1e-12)
    pose = ctl.value("actual_TCP_pose")
    np.testing.assert_allclose(pose_from_xyz_rotvec(pose[:3], pose[3:]), robot.fk(ctl.arm.q), atol=1e-9)


def test_a_slow_emulator_catching_up_lets_its_rtde_streams_in_between_cycles():
    """An emulator slower than its time scale (a loaded host: here each 2 ms cycle takes 1 ms or more of wall clock at
    time scale 4) catches up cycle by cycle, and the RTDE senders take the controller between cycles, as between a
    real controller's: the stream's packages stay a few cycles apart. Held over the whole catch-up, the lock let a
    package out once per MAX_CATCH_UP_S x 4 = 200 ms of controller time (the blended corner of a path fell between
    two packages)."""
    ctl = controller()
    step = ctl.step

    def slow_step(dt):
        time.sleep(0.001)
        step(dt)

    ctl.step = slow_step
    em = Emulator(ctl, time_scale=4.0)
    tick = threading.Thread(target=em._tick, daemon=True)
    tick.start()
    seen, until = [], time.monotonic() + 0.6
    try:
        while len(seen) < 60 and time.monotonic() < until:  # a sender's looks, as RTDEHandler.send_outputs takes them
            with ctl.lock:
                seen.append(ctl.time)
            time.sleep(0.002)
    finally:
        em.stopping.set()
        tick.join(timeout=2.0)
    gaps = np.diff(seen[1:])
    assert len(gaps) >= 5 and gaps.max() > 0, seen  # the controller ran meanwhile
    assert gaps.max() < MAX_CATCH_UP_S * 4 / 2, gaps  # controller time between two packages
