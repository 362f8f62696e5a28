"""The bin world's physics stays stable where MuJoCo's default integrator did not (the MUJOCO_LOG.TXT once in
the repository: "Nan, Inf or huge value in QACC at DOF 66", the first DOF of item 11 of a pile).

MuJoCo's semi-implicit Euler step applies a tumbling body's gyroscopic forces explicitly: at the world's 5 ms
step an item spinning fast in free flight gains energy every step until its accelerations overflow, on that
item's DOFs alone. Both scenes below failed so before `BinWorld.settle` bounded an item's spin
(`sim_drivers.world.MAX_SPIN`)."""


import mujoco
import numpy as np
import yaml

from conftest import ROOT
from kinematics.transforms import rot_x, rot_y, rot_z
from sim_drivers.items import load_library
from sim_drivers.scene import Bin
from sim_drivers.world import MAX_SPIN, BinWorld

BADQACC = mujoco.mjtWarning.mjWARN_BADQACC
AXIS = np.array([1.0, 0.6, 0.3]) / np.linalg.norm([1.0, 0.6, 0.3])  # off every principal axis


def sim_bins() -> dict[str, Bin]:
    """config/sim.yaml's two bins."""
    bins = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())["bins"]
    out = {}
    for name, key in (("A", "pick"), ("B", "place")):
        T = np.eye(4)
        r, p, y = bins[key]["pose"]["rpy"]
        T[:3, :3], T[:3, 3] = rot_z(y) @ rot_y(p) @ rot_x(r), bins[key]["pose"]["xyz"]
        out[name] = Bin(name, T, tuple(bins[key]["size"]))
    return out


def consumer() -> list:
    return load_library([ROOT / "config" / "items" / "consumer.yaml"])


def stable(w: BinWorld) -> bool:
    d = w.d
    return d.warning[BADQACC].number == 0 and bool(np.all(np.isfinite(d.qacc)) and np.all(np.isfinite(d.qpos)))


def test_an_item_thrown_tumbling_out_of_a_seeded_pile_comes_down_stable():
    """The pile of sim.yaml's consumer set for world seed 2 (15 items; item 11 a shampoo bottle, whose centre
    of mass is off its frame, so its x DOF, 66, overflows first): the bottle flung up out of the pile with a
    spin, as a squeezed item can be, then the world settles. Before the fix: BADQACC at DOF 66 within 0.6 s."""
    w = BinWorld(sim_bins(), consumer(), seed=2)
    w.reset("A")
    i = 11
    assert len(w.items) == 15 and w.items[i].type.name == "shampoo_bottle"
    T = w.bin_pose("A")
    T[2, 3] += 0.30
    w.set_item_pose(i, T, settle=False)
    v = w._vadr[i]
    w.d.qvel[v:v + 3] = [0.0, 0.0, 1.5]
    w.d.qvel[v + 3:v + 6] = 250.0 * AXIS
    w.settle()
    assert stable(w), f"BADQACC at DOF {w.d.warning[BADQACC].lastinfo}"


def test_a_tumbling_item_stays_finite():
    """A cereal box alone in free flight (gravity off), tumbling at 40 rad/s for 5 s of the world's own
    stepping: its spin stays bounded and the physics finite. Before the bound it overflowed after ~2 s."""
    lib = [t for t in consumer() if t.name == "cereal_box"]
    w = BinWorld(sim_bins(), lib, seed=0, n_items=(1, 1))
    w.reset("A")
    w.m.opt.gravity[:] = 0.0
    T = w.bin_pose("A")
    T[2, 3] += 1.0  # clear of everything
    w.set_item_pose(0, T, settle=False)
    w.d.qvel[3:6] = 40.0 * AXIS
    assert w.settle(max_time=5.0, tol=0.0) >= 5.0 - 1e-9  # tol 0: steps on, spinning, for all of it
    assert stable(w), f"BADQACC at DOF {w.d.warning[BADQACC].lastinfo}"
    assert 0 < np.linalg.norm(w.d.qvel[3:6]) <= MAX_SPIN + 1e-9
