"""The guided approach near a bin wall (issue 26): the cup's disc, where the arm goes down, against the wall's inner
faces (cell.approach.wall_gap) with descent.approach.wall_clearance to spare, instead of a blanket distance; and the
flange over the rims at the probe's deepest (cell.preflight.check_config). A flat synthetic frame under config/sim.yaml's
camera: no simulator, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from cell.approach import plan_approach, wall_gap
from cell.config import ConfigError, load_config, set_dotted
from cell.depth_model import Prediction
from cell.policy import Grasp
from cell.preflight import check_config
from cell.safety import Box, SafetyLimits
from conftest import sim_dict, write_config
from drivers.base import Frame
from kinematics import Intrinsics
from kinematics.transforms import transform_points


def _cfg(tmp_path, **over):
    d = sim_dict()
    d["cell"]["data_dir"] = str(tmp_path / "data")
    set_dotted(d, "descent.approach.sensor_guided", True)  # the sensor's depth guides: no model needed
    for dotted, value in over.items():
        set_dotted(d, dotted, value)
    return load_config(write_config(tmp_path, d))


def _plan(cfg, b: Box, local_xy, depth: float, z_hat: float | None = None, image: np.ndarray | None = None):
    """The plan at the pixel that sees bin `b`'s point `local_xy` (m from its centre along its axes) at camera depth
    `depth`, on a frame that sees a flat surface at that depth everywhere (or `image`); `z_hat`: a model's depth
    there instead of the sensor's (sigma 3 mm)."""
    c = cfg.camera
    i = c.intrinsics
    cam = Intrinsics(c.width, c.height, i.fx, i.fy, i.ppx, i.ppy)
    T = c.T_base_cam.matrix()
    xy = b.from_local_xy(np.asarray(local_xy, float))[0]
    target = np.array([xy[0], xy[1], T[2, 3] - depth])  # the camera looks straight down
    uv = cam.project(transform_points(np.linalg.inv(T), target[None]))[0]
    image = np.full((c.height, c.width), depth, np.float32) if image is None else image.astype(np.float32)
    frame = Frame(np.zeros((c.height, c.width, 3), np.uint8), image, cam, "t", 0.0, 0)
    pred = None if z_hat is None else Prediction(np.full(frame.depth.shape, z_hat, np.float32),
                                                 np.full(frame.depth.shape, 0.003 ** 2, np.float32), "m")
    limits = SafetyLimits(cfg)
    return plan_approach(frame, Grasp((float(uv[0]), float(uv[1])), target, True, "test"), pred, cfg.descent, b, T,
                         limits.travel_z, cfg.gripper.cup_diameter), target


@pytest.mark.parametrize("yaw", [0.0, 0.3])
def test_the_cups_disc_against_the_walls_inner_faces_decides(tmp_path, yaw):
    """On the floor of the pick bin (turned or not), 3 cm from a side wall (policy.wall_margin: the old 5 cm rule's
    fallback) the rim clears the wall by 13 mm, more than the 1 cm clearance: guided. At 2 cm the rim is 3 mm from it,
    and at 1.2 cm it would overlap the wall: both the slow descent, for "wall". The same along the other axis."""
    cfg = _cfg(tmp_path)
    assert cfg.descent.approach.wall_clearance == 0.01
    a = SafetyLimits(cfg).bins["A"]
    half = a.half_xy if not yaw else np.array([0.11, 0.12])  # turned, a smaller one stays in the camera's view
    b = Box(np.r_[a.centre[:2] - half, a.lo[2]], np.r_[a.centre[:2] + half, a.hi[2]], yaw)
    h, r, floor = b.half_xy, cfg.gripper.cup_diameter / 2, cfg.camera.T_base_cam.xyz[2] - float(b.lo[2])
    for axis in (0, 1):
        for dist, guided in ((0.03, True), (0.02, False), (0.012, False)):
            at = np.zeros(2)
            at[axis] = -(h[axis] - dist)
            at[1 - axis] = 0.02
            plan, target = _plan(cfg, b, at, floor)
            assert wall_gap(b, target, r) == pytest.approx(dist - r, abs=1e-6)
            assert plan.guided is guided and plan.fallback == (None if guided else "wall"), (axis, dist, plan)
            if guided:
                assert plan.xy == pytest.approx(tuple(target[:2]), abs=1e-6) and plan.standoff_z is not None


def test_a_wall_is_checked_where_the_arm_goes_down_not_at_the_sensors_point(tmp_path):
    """On an item top 10 cm over the floor, 3 cm from the outer wall: guided by the sensor. A model that puts the
    surface 4 cm deeper (within max_disagreement) sends the arm down where the oblique ray meets its depth, 1.7 cm
    further out, where the rim would overlap the wall: "wall", though the sensor's point is clear."""
    cfg = _cfg(tmp_path)
    b = SafetyLimits(cfg).bins["A"]
    at, d = (0.0, -(b.half_xy[1] - 0.03)), cfg.camera.T_base_cam.xyz[2] - float(b.lo[2]) - 0.10
    plan, target = _plan(cfg, b, at, d)
    assert plan.guided and plan.source == "sensor"
    plan, _ = _plan(cfg, b, at, d, z_hat=d + 0.04)
    assert not plan.guided and plan.fallback == "wall" and plan.source == "model"
    assert wall_gap(b, plan.xy, cfg.gripper.cup_diameter / 2) < 0 < wall_gap(b, target, cfg.gripper.cup_diameter / 2)


def test_an_item_seen_obliquely_under_the_cup_bounds_the_stand_off(tmp_path):
    """A model sure of the floor at a pixel 7 cm from the outer wall, where the cup going straight down meets a 15 cm
    block 5-15 mm beside its centre. Seen obliquely, the block's top shows 10.5 px further out than the floor under
    the cup, outside a disc about the pixel (the cup and its margin: 6.6 px), which once left the stand-off 2 cm
    over the floor, 13 cm into the block. The readings' own points, tested in the base frame, bound it over the
    block."""
    cfg = _cfg(tmp_path)
    b, cam_z = SafetyLimits(cfg).bins["A"], cfg.camera.T_base_cam.xyz[2]
    image = np.full((cfg.camera.height, cfg.camera.width), cam_z, np.float32)
    image[119:121, 62:66] = cam_z - 0.15  # rays meeting the block's top at y -0.305 .. -0.315 (x 0.44 .. 0.46)
    plan, _ = _plan(cfg, b, (0.0, -(b.half_xy[1] - 0.07)), cam_z, z_hat=cam_z, image=image)
    assert plan.guided and plan.standoff_z == pytest.approx(0.15 + cfg.descent.approach.margin, abs=1e-6), plan


def test_the_walls_own_readings_do_not_raise_the_stand_off(tmp_path):
    """3 cm from the x wall (the rim 13 mm clear of it) the sensor sees the wall's top and its inner face within the
    cup's widened footprint: the cup cannot meet them (wall_gap), so the stand-off is the model's, 1.9 cm over the
    floor, not over the face's readings 4-9 cm up. Where the same readings are an item's, inside the bin, they count."""
    cfg = _cfg(tmp_path)
    b, cam_z = SafetyLimits(cfg).bins["A"], cfg.camera.T_base_cam.xyz[2]
    c = cfg.camera.intrinsics
    u = np.arange(cfg.camera.width)
    off = (c.ppx - u) / c.fx  # the ray's x slope towards the wall at x 0.30 (the camera is over x 0.45)
    half = b.half_xy[0]
    row = np.where(off * (cam_z - b.hi[2]) >= half, cam_z - b.hi[2],  # the wall's top
                   np.where(off * cam_z >= half, half / np.maximum(off, 1e-9), cam_z))  # its inner face, the floor
    image = np.tile(row, (cfg.camera.height, 1))
    at = (-(half - 0.03), 0.0)
    plan, _ = _plan(cfg, b, at, cam_z, z_hat=cam_z, image=image)
    a = cfg.descent.approach
    assert plan.guided and plan.standoff_z == pytest.approx(a.k * 0.003 + a.margin, abs=1e-6), plan
    moved = Box(b.lo - [0.05, 0, 0], b.hi, 0.0)  # the same readings 5 cm inside a wider bin: an item's
    plan, _ = _plan(cfg, moved, (b.centre[0] - half + 0.03 - moved.centre[0], 0.0), cam_z, z_hat=cam_z, image=image)
    assert plan.guided and plan.standoff_z > 0.05, plan


def test_a_larger_clearance_falls_back_sooner(tmp_path):
    cfg = _cfg(tmp_path, **{"descent.approach.wall_clearance": 0.02})
    b = SafetyLimits(cfg).bins["A"]
    plan, _ = _plan(cfg, b, (0.0, -(b.half_xy[1] - 0.03)), cfg.camera.T_base_cam.xyz[2] - float(b.lo[2]))
    assert plan.fallback == "wall"  # 13 mm of rim gap is under 2 cm


@pytest.mark.parametrize("value, says", [
    (-0.001, "greater than or equal to 0"), (0.5, "less than or equal to 0.1"), ("1cm", "number"),
    (float("nan"), "finite"), (True, "number"),
])
def test_a_bad_wall_clearance_is_refused_by_name_in_one_line(tmp_path, value, says):
    with pytest.raises(ConfigError) as exc:
        _cfg(tmp_path, **{"descent.approach.wall_clearance": value})
    msg = str(exc.value)
    assert "\n" not in msg and "descent.approach.wall_clearance:" in msg and says in msg, msg


def test_the_old_wall_distance_is_refused_with_what_replaced_it(tmp_path):
    with pytest.raises(ConfigError) as exc:
        _cfg(tmp_path, **{"descent.approach.wall_distance": 0.05})
    msg = str(exc.value)
    assert "\n" not in msg and "descent.approach.wall_distance: unknown key (replaced by descent.approach.wall_clearance" in msg, msg


def test_check_config_keeps_the_flange_over_the_rims(tmp_path):
    """config/sim.yaml's 150 mm tool puts the flange 26 mm over the 12 cm rims at the probe's deepest; a 100 mm tool
    would take the flange (and the wrist, wider than the cup) 24 mm below them: refused, naming the field."""
    assert not [p for p in check_config(_cfg(tmp_path)) if "flange" in p]
    problems = [p for p in check_config(_cfg(tmp_path, **{"robot.tool_offset": [0.0, 0.0, 0.10, 0.0, 0.0, 0.0]}))
                if "flange" in p]
    assert len(problems) == 2 and all(p.startswith("robot.tool_offset:") for p in problems), problems
    assert "0.024 m below the rim of bins.pick" in problems[0], problems
