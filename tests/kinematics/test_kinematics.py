"""Built-in UR models on Pinocchio: FK against the independent numpy DH chain, calibration
deltas, tool offsets, Jacobian and IK."""
import numpy as np
import pytest

from kinematics import (
    UR_DH,
    IKError,
    dh_fk,
    invert_transform,
    load_robot,
    make_transform,
    matrix_to_rotvec,
    pose_from_xyz_rotvec,
    read_ur_calibration,
)
from kinematics.transforms import rot_z

MODELS = ("ur5e", "ur10e", "ur5")


def rand_q(robot, rng, n):
    return rng.uniform(robot.lower, robot.upper, size=(n, robot.nq))


@pytest.mark.parametrize("name", MODELS)
def test_fk_matches_numpy_dh(name):
    robot = load_robot(name)
    rng = np.random.default_rng(1)
    for q in rand_q(robot, rng, 250):
        T = robot.fk(q)
        ref = dh_fk(q, UR_DH[name])
        assert np.max(np.abs(T[:3, 3] - ref[:3, 3])) < 1e-9
        assert np.max(np.abs(T[:3, :3] - ref[:3, :3])) < 1e-9
        assert T[3].tolist() == [0.0, 0.0, 0.0, 1.0]
        assert robot.tooltip_z(q) == pytest.approx(ref[2, 3], abs=1e-9)
        np.testing.assert_allclose(robot.tooltip_position(q), ref[:3, 3], atol=1e-9)


def test_zero_pose_is_ur_home_geometry():
    # At q = 0 a UR arm lies stretched along -x of its base frame (a2, a3 < 0), the wrist
    # offsets d4 + d6 along -y, d5 down from the shoulder height d1, and the flange's z axis
    # points along -y. Checked against the published numbers, not against dh_fk.
    p = UR_DH["ur5e"]
    T = load_robot("ur5e").fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [p.a[1] + p.a[2], -(p.d[3] + p.d[5]), p.d[0] - p.d[4]], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_fk_of_a_list_returns_a_fresh_array():
    robot = load_robot("ur5e")
    T1 = robot.fk([0.1, -1.2, 1.0, -1.4, -1.57, 0.3])
    T1_copy = T1.copy()
    robot.fk(np.zeros(6))
    np.testing.assert_array_equal(T1, T1_copy)  # not a view into Pinocchio's Data


def test_fk_refuses_a_wrong_number_of_joints():
    with pytest.raises(ValueError):
        load_robot("ur5e").fk(np.zeros(5))


def test_limits():
    robot = load_robot("ur10e")
    assert robot.nq == 6 and robot.name == "ur10e"
    np.testing.assert_allclose(robot.upper, [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])
    np.testing.assert_allclose(robot.lower, -robot.upper)


def test_delta_d_joint1_shifts_tool_z_exactly():
    rng = np.random.default_rng(2)
    nominal = load_robot("ur5e")
    cal = {"delta_d": [0.0123, 0, 0, 0, 0, 0]}
    calibrated = load_robot("ur5e", calibration=cal)
    for q in rand_q(nominal, rng, 20):
        d = calibrated.fk(q) - nominal.fk(q)
        np.testing.assert_allclose(d[:3, 3], [0, 0, 0.0123], atol=1e-12)
        np.testing.assert_allclose(d[:3, :3], 0, atol=1e-12)


def test_delta_theta_joint1_rotates_arm_about_base_z():
    rng = np.random.default_rng(3)
    nominal = load_robot("ur10e")
    calibrated = load_robot("ur10e", calibration={"delta_theta": [0.2, 0, 0, 0, 0, 0]})
    Rz = make_transform(rot_z(0.2), np.zeros(3))
    for q in rand_q(nominal, rng, 20):
        np.testing.assert_allclose(calibrated.fk(q), Rz @ nominal.fk(q), atol=1e-12)


def test_full_calibration_matches_dh_with_deltas():
    rng = np.random.default_rng(4)
    cal = {k: rng.normal(0, 1e-3, 6).tolist() for k in ("delta_theta", "delta_a", "delta_d", "delta_alpha")}
    robot = load_robot("ur5", calibration=cal)
    p = UR_DH["ur5"]
    ref_params = dict(
        a=np.add(p.a, cal["delta_a"]),
        d=np.add(p.d, cal["delta_d"]),
        alpha=np.add(p.alpha, cal["delta_alpha"]),
        theta=cal["delta_theta"],
    )
    moved = 0.0
    for q in rand_q(robot, rng, 50):
        T = robot.fk(q)
        np.testing.assert_allclose(T, dh_fk(q, ref_params), atol=1e-12)
        moved = max(moved, np.linalg.norm(T[:3, 3] - dh_fk(q, p)[:3, 3]))
    assert moved > 1e-4  # the deltas really changed the arm


# The layout of a controller's calibration.conf (values made up: only parsing is tested here).
UR_CALIBRATION_CONF = """\
[mounting]
delta_theta = [ 1.1e-05, -0.3241, 2.7019,  -2.3778, -5.2e-06, 1.3e-06]
delta_a = [ 6.1e-05, 0.2371, 0.000711, 6.5e-05, -3.2e-05,
            0]
delta_d = [ 0.000221, -44.25, 86.97, -42.72, -4.1e-05, -0.000152]
delta_alpha = [ -0.000213, 0.00117, 0.00331, -0.000341, 0.000312, 0]
joint_checksum = [ 1066, 2185, 1354, 1163, 1081, 1012]
calibration_status = 2

[kinematics]
delta_d = [ 9, 9, 9, 9, 9, 9]  # not the mounting section: must be ignored
"""


def test_read_ur_calibration(tmp_path):
    path = tmp_path / "calibration.conf"
    path.write_text(UR_CALIBRATION_CONF)
    cal = read_ur_calibration(path)
    assert cal["delta_theta"] == [1.1e-05, -0.3241, 2.7019, -2.3778, -5.2e-06, 1.3e-06]
    assert cal["delta_a"][1] == 0.2371 and cal["delta_a"][5] == 0.0  # wrapped list
    assert cal["delta_d"][1] == -44.25
    assert cal["delta_alpha"][2] == 0.00331
    # A path works in load_robot too, and means the same as the parsed dict.
    q = np.array([0.3, -1.1, 1.4, -1.9, -1.5, 0.2])
    np.testing.assert_allclose(load_robot("ur5e", calibration=path).fk(q), load_robot("ur5e", calibration=cal).fk(q))
    bad = tmp_path / "bad.conf"
    bad.write_text("[mounting]\ndelta_d = [1, 2, 3]\n")
    with pytest.raises(ValueError, match="delta_d"):
        read_ur_calibration(bad)


def test_an_unknown_calibration_key_is_named():
    with pytest.raises(ValueError, match="delta_x"):
        load_robot("ur5e", calibration={"delta_x": [0] * 6})


def test_an_unknown_robot_is_named():
    with pytest.raises(ValueError, match="unknown robot"):
        load_robot("ur42")


@pytest.mark.parametrize(
    "offset",
    [
        [0.0, 0.0, 0.2, 0.0, 0.0, 0.0],
        [0.01, -0.02, 0.15, 0.3, -0.2, 1.0],
        pose_from_xyz_rotvec([0.03, 0.0, 0.1], [0.0, np.pi / 2, 0.0]),
    ],
)
def test_tool_offset_in_flange_frame(offset):
    rng = np.random.default_rng(5)
    flange = load_robot("ur5e")
    tool = load_robot("ur5e", tool_offset=offset)
    T_flange_tool = offset if np.shape(offset) == (4, 4) else pose_from_xyz_rotvec(offset[:3], offset[3:])
    for q in rand_q(flange, rng, 20):
        T0 = flange.fk(q)
        np.testing.assert_allclose(tool.fk(q), T0 @ T_flange_tool, atol=1e-12)
        np.testing.assert_allclose(tool.fk_frame(q, "tool0"), T0, atol=1e-12)


def test_pure_z_offset_moves_tooltip_along_flange_z():
    flange = load_robot("ur10e")
    tool = load_robot("ur10e", tool_offset=[0, 0, 0.2, 0, 0, 0])
    q = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])  # flange facing down
    T0 = flange.fk(q)
    np.testing.assert_allclose(T0[:3, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(tool.tooltip_position(q), T0[:3, 3] + [0, 0, -0.2], atol=1e-12)
    assert tool.tooltip_z(q) == pytest.approx(flange.tooltip_z(q) - 0.2, abs=1e-12)


def test_bad_tool_offset():
    with pytest.raises(ValueError):
        load_robot("ur5e", tool_offset=[0, 0, 0.1])
    with pytest.raises(ValueError):
        load_robot("ur5e", tool_offset=np.ones((4, 4)))


def test_jacobian_matches_finite_differences():
    robot = load_robot("ur5e", tool_offset=[0, 0, 0.12, 0, 0, 0])
    rng = np.random.default_rng(6)
    eps = 1e-6
    for q in rand_q(robot, rng, 10):
        J = robot.jacobian(q)
        assert J.shape == (6, 6)
        T = robot.fk(q)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = eps
            Tp, Tm = robot.fk(q + dq), robot.fk(q - dq)
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * eps)
            w = matrix_to_rotvec(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * eps)
            np.testing.assert_allclose(J[:3, j], v, atol=1e-6)
            np.testing.assert_allclose(J[3:, j], w, atol=1e-6)
        assert np.allclose(T, robot.fk(q))


def _well_conditioned_targets(robot, rng, n, margin=0.35):
    """Random joint targets inside the limits, away from singular configurations (a stretched
    or folded elbow, aligned wrist axes), where the IK solution near the seed is unique."""
    out = []
    while len(out) < n:
        q = rng.uniform(robot.lower + margin, robot.upper - margin)
        if np.linalg.svd(robot.jacobian(q), compute_uv=False)[-1] > 0.02:
            out.append(q)
    return out


@pytest.mark.parametrize("name", MODELS)
def test_ik_from_noisy_seeds(name):
    robot = load_robot(name, tool_offset=[0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(7)
    for q_target in _well_conditioned_targets(robot, rng, 60):
        T = robot.fk(q_target)
        q = robot.ik(T, q_target + rng.normal(0.0, 0.3, 6))
        assert robot.within_limits(q)
        T_got = robot.fk(q)
        assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) < 1e-6
        assert np.linalg.norm(matrix_to_rotvec(T_got[:3, :3].T @ T[:3, :3])) < 1e-6


def test_ik_solves_the_pose_not_the_joint_values():
    # Wrist 3 at +6 rad and at 6 - 2 pi give the same pose: seeded near the latter, IK must
    # settle there (inside the +-2 pi limits) rather than swing a full turn.
    robot = load_robot("ur5e")
    q_target = np.array([0.4, -1.3, 1.6, -1.8, -1.4, 6.0])
    seed = q_target + np.array([0.05, -0.05, 0.05, 0.05, -0.05, 0.05 - 2 * np.pi])
    q = robot.ik(robot.fk(q_target), seed)
    assert robot.within_limits(q)
    assert q[5] == pytest.approx(6.0 - 2 * np.pi, abs=1e-6)
    np.testing.assert_allclose(robot.fk(q), robot.fk(q_target), atol=1e-6)


def test_ik_unreachable_raises_with_residual():
    robot = load_robot("ur5e")
    T = np.eye(4)
    T[:3, 3] = [5.0, 0.0, 0.3]
    with pytest.raises(IKError, match="residual") as info:
        robot.ik(T, np.array([0.0, -1.5, 1.5, -1.5, -1.5, 0.0]))
    assert info.value.residual > 3.0  # at least the ~4 m it cannot reach
    assert robot.within_limits(info.value.q)


def test_ik_round_trip_with_inverse_transform():
    # Target given as the inverse of an inverse: guards against T_a_b / T_b_a mix-ups.
    robot = load_robot("ur10e")
    q0 = np.array([-0.5, -1.0, 1.2, -1.7, -1.6, 0.4])
    T = invert_transform(invert_transform(robot.fk(q0)))
    q = robot.ik(T, q0 + 0.2)
    np.testing.assert_allclose(robot.fk(q), robot.fk(q0), atol=1e-6)


def test_real_factory_calibration_stays_near_nominal():
    # A real UR10 (CB3) factory calibration, from the test data of Universal Robots' ROS
    # calibration package: joints 2-4 are parallel, so the solver parks hundreds of metres
    # in compensating d offsets. Added to the nominal DH table (the controller's convention)
    # the arm must still move only by millimetres; any other convention (sign, theta applied
    # elsewhere) would put it metres away.
    from kinematics.dh import DHParams
    from kinematics.robot import RobotModel, build_dh_model

    ur10 = DHParams(
        a=(0, -0.612, -0.5723, 0, 0, 0),
        d=(0.1273, 0, 0, 0.163941, 0.1157, 0.0922),
        alpha=(np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0),
    )
    cal = {
        "delta_d": [-0.000144894975118076, 303.469135666158195, -309.88394307789747, 6.41459904397394975,
                    -4.48232900190081995e-05, -0.00087071402790364627],
        "delta_a": [0.000108651068627930, 0.240324175250532346, 0.00180628180213493472, 2.63076149165684402e-05,
                    3.96638632500012715e-06, 0.0],
        "delta_theta": [1.59613525316931737e-07, -0.917209621528830232, 7.12936131346499469, 0.0710299029424392298,
                        -1.64258976526054923e-06, 9.17286101034808787e-08],
        "delta_alpha": [-0.000444781952841921679, -0.00160215112531214153, 0.00631917793331091861,
                        -0.00165055247340828437, 0.000763682515545038854, 0.0],
    }
    calibrated = ur10.with_calibration(cal)
    robot = RobotModel("ur10-cb3", *build_dh_model(calibrated), dh=calibrated)
    rng = np.random.default_rng(8)
    shifts = []
    for q in rng.uniform(-np.pi, np.pi, (100, 6)):
        T = robot.fk(q)
        np.testing.assert_allclose(T, dh_fk(q, calibrated), atol=1e-9)
        shifts.append(np.linalg.norm(T[:3, 3] - dh_fk(q, ur10)[:3, 3]))
    assert 5e-4 < np.median(shifts) and max(shifts) < 5e-3  # 1.8 mm median, 3.3 mm max seen
