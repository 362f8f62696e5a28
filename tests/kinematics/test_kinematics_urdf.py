"""A URDF loads through the same API, and example-robot-data's UR5 URDF is the built-in ur5.

Frames of ur_description's ur5_robot.urdf (as shipped by example-robot-data):
- its root is `world` = `base_link`, ROS's base, which is the UR controller's `base`
  rotated 180 deg about z (the URDF even carries a `base` link at rpy 0 0 -pi under
  base_link). So T_URbase_baselink = Rz(pi), and the test applies exactly that.
- its `tool0` (rpy -pi/2 0 0 on wrist_3_link) is the UR flange frame: no fixed transform
  is needed on the tool side (checked below to 1e-9).
- its joint origins are not DH: shoulder/elbow/wrist offsets 0.13585, -0.1197 and 0.093 m
  along y sum to d4 = 0.10915, and pi/2 is written as 1.57079632679 (pi as 3.14159265359),
  which is off by ~5e-12 rad; the resulting disagreement is ~1.5e-11 m, far below 1e-9.
"""
import importlib
import site
import sys
from pathlib import Path

import numpy as np
import pytest

from kinematics import load_robot, make_transform
from kinematics.transforms import rot_z

URDF_REL = Path("ur_description") / "urdf" / "ur5_robot.urdf"


def find_example_robot_data_urdf() -> Path | None:
    """example-robot-data's ur5_robot.urdf: via its Python module where it has one (<= 4.x,
    or example-robot-data-loaders), else in the cmeel prefix the 5.x/6.x wheels install."""
    try:
        erd = importlib.import_module("example_robot_data")
        base = Path(erd.getModelPath(str(URDF_REL)))
        for cand in (base / "robots" / URDF_REL, base / URDF_REL):
            if cand.is_file():
                return cand
    except Exception:  # missing module, or a getModelPath that cannot find it
        pass
    roots = [*site.getsitepackages(), site.getusersitepackages(), *sys.path, sys.prefix]
    for root in roots:
        for share in ("cmeel.prefix/share/example-robot-data/robots", "share/example-robot-data/robots"):
            cand = Path(root) / share / URDF_REL
            if cand.is_file():
                return cand
    return None


URDF = find_example_robot_data_urdf()
pytestmark = pytest.mark.skipif(URDF is None, reason="example-robot-data (ur5_robot.urdf) not installed")

T_URBASE_BASELINK = make_transform(rot_z(np.pi), np.zeros(3))


def test_urdf_frames_are_what_we_assume():
    urdf = load_robot(URDF)
    model = urdf.model
    assert urdf.nq == 6
    assert model.frames[urdf.flange_frame_id].name == "tool0"
    # The URDF's own `base` link is ROS base_link turned by -pi about z: our fixed transform.
    T_baselink_base = model.frames[model.getFrameId("base")].placement.homogeneous
    np.testing.assert_allclose(np.linalg.inv(T_baselink_base), T_URBASE_BASELINK, atol=1e-11)
    np.testing.assert_allclose(urdf.upper, load_robot("ur5").upper)
    np.testing.assert_allclose(urdf.lower, load_robot("ur5").lower)


def test_urdf_ur5_matches_builtin_ur5():
    urdf = load_robot(URDF)
    dh = load_robot("ur5")
    rng = np.random.default_rng(11)
    worst = 0.0
    for q in rng.uniform(dh.lower, dh.upper, size=(300, 6)):
        T_urdf = T_URBASE_BASELINK @ urdf.fk(q)
        T_dh = dh.fk(q)
        worst = max(worst, np.max(np.abs(T_urdf - T_dh)))
    assert worst < 1e-9, worst


def test_a_urdf_with_a_tool_offset_matches_the_dh_model():
    offset = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]
    urdf = load_robot(URDF, tool_offset=offset)
    dh = load_robot("ur5", tool_offset=offset)
    q = np.array([0.3, -1.2, 1.5, -1.9, -1.6, 0.4])
    np.testing.assert_allclose(T_URBASE_BASELINK @ urdf.fk(q), dh.fk(q), atol=1e-9)


def test_urdf_ik_with_a_tool_offset_reaches_its_fk_pose():
    urdf = load_robot(URDF, tool_offset=[0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
    q = np.array([0.3, -1.2, 1.5, -1.9, -1.6, 0.4])
    T = urdf.fk(q)
    q_ik = urdf.ik(T, q + 0.2)
    np.testing.assert_allclose(urdf.fk(q_ik), T, atol=1e-6)


def test_urdf_refuses_calibration():
    with pytest.raises(ValueError, match="URDF"):
        load_robot(URDF, calibration={"delta_d": [0.01, 0, 0, 0, 0, 0]})


def test_urdf_without_tool0_uses_last_joint(tmp_path):
    text = URDF.read_text()
    stripped = text.replace('name="tool0"', 'name="flange_x"').replace('link="tool0"', 'link="flange_x"')
    path = tmp_path / "ur5_no_tool0.urdf"
    path.write_text(stripped)
    robot = load_robot(path)
    assert robot.model.frames[robot.flange_frame_id].name == "wrist_3_joint"


def test_urdf_with_its_own_tooltip_frame_name(tmp_path):
    # A URDF that already has a link called `tooltip` must not swallow our tool offset.
    text = URDF.read_text().replace('name="ee_link"', 'name="tooltip"').replace('link="ee_link"', 'link="tooltip"')
    path = tmp_path / "ur5_tooltip.urdf"
    path.write_text(text)
    plain = load_robot(URDF)
    robot = load_robot(path, tool_offset=[0, 0, 0.1, 0, 0, 0])
    q = np.array([0.2, -1.0, 1.1, -1.5, -1.6, 0.3])
    np.testing.assert_allclose(robot.fk(q), plain.fk(q) @ robot.T_flange_tool, atol=1e-12)
