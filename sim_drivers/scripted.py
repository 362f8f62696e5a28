"""A scripted oracle that picks with ground truth: the tests' and the benchmark's stand-in for the
cell's loop (it knows where the items are, so it shows what the sim does, not how well a policy does)."""

from __future__ import annotations

import numpy as np

from drivers.base import ContactResult, StopReason
from sim_drivers.sim_cell import SimCell

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z along base -z


def tool_pose(xyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = TOOL_DOWN
    T[:3, 3] = xyz
    return T


def safe_height(cell: SimCell) -> float:
    """Travel height: the higher bin rim plus the configured clearance plus the tallest item."""
    cfg = cell.config
    rims = max(cell.world.bin_pose(n)[2, 3] + cell.world.bin_box(n)[1][2] for n in cell.world.bin_names)
    return float(min(rims + cfg.safety.clearance + 0.15, cfg.safety.workspace.max[2]))


def poke(cell: SimCell, xy, vacuum: bool = True, speed: float = 0.05) -> ContactResult:
    """Move above `xy` at the travel height, descend until contact (vacuum on if asked)."""
    arm, cfg = cell.arm, cell.config
    z0 = safe_height(cell)
    arm.move_to(tool_pose([xy[0], xy[1], z0]), cfg.safety.max_speed, cfg.safety.max_acceleration)
    if vacuum:
        cell.gripper.vacuum_on()
    floor = min(cell.world.bin_pose(n)[2, 3] for n in cell.world.bin_names)
    return arm.descend_until_contact(min(speed, cfg.safety.max_descent_speed),
                                     z0 - floor + cfg.gripper.compression + 0.001,
                                     cfg.descent.force_threshold, cell.gripper)


def best_spot(cell: SimCell, item: int, rng: np.random.Generator, tries: int = 30) -> tuple[np.ndarray, float]:
    """A point on `item` where the cup's whole footprint lands on it and is flattest (ray casting the
    truth); returns (xy, spread of the footprint in m, inf if no spot was found)."""
    w = cell.world
    T = w.item_pose(item)
    h = np.abs(T[:3, :3]) @ np.asarray(w.items[item].extents)  # the item's box in base axes
    disc = cell.arm.disc
    best, score = T[:2, 3].copy(), np.inf
    for k in range(tries):
        xy = T[:2, 3] + (0.0 if k == 0 else rng.uniform(-1, 1, 2) * h[:2])
        z, g, n = w.cast_down(xy + disc, 3.0)
        if not np.all(np.isfinite(z)) or np.any(w.geom_item[g] != item):
            continue
        A = np.column_stack([disc, np.ones(len(disc))])
        coef, *_ = np.linalg.lstsq(A, z, rcond=None)
        r = z - A @ coef
        s = float(r.max() - r.min()) + 0.01 * float(np.hypot(coef[0], coef[1]))  # bumpy, then steep
        if s < score:
            best, score = xy, s
    return np.asarray(best), score


def pick_to(cell: SimCell, item: int, place_bin: str, rng: np.random.Generator) -> bool:
    """Poke the best spot on `item`; on a seal carry it over `place_bin` and let go. True if it sealed."""
    cfg = cell.config
    res = poke(cell, best_spot(cell, item, rng)[0])
    arm = cell.arm
    T = arm.tcp_pose()
    z0 = safe_height(cell)
    # The vacuum builds after the contact: wait for it at the contact pose, as the pick loop does.
    sealed = res.reason == StopReason.VACUUM_SEAL or cell.gripper.wait_seal(cfg.gripper.seal_wait_s)
    arm.move_to(tool_pose([T[0, 3], T[1, 3], z0]), cfg.safety.max_speed, cfg.safety.max_acceleration)
    if sealed and cell.gripper.has_seal():
        T, size = cell.world.bin_pose(place_bin), cell.world.bin_box(place_bin)[1]
        xy = (T[:3, :3] @ np.array([*(rng.uniform(-0.3, 0.3, 2) * size[:2]), 0.0]) + T[:3, 3])[:2]  # bin axes
        arm.move_to(tool_pose([xy[0], xy[1], z0]), cfg.safety.max_speed, cfg.safety.max_acceleration)
    cell.gripper.vacuum_off()
    return sealed


def clear_bin(cell: SimCell, pick_bin: str = "A", place_bin: str = "B", max_attempts: int = 200,
              seed: int = 0) -> int:
    """Pick items out of `pick_bin` (the one with the flattest reachable spot first, sometimes a random
    one) until it is empty; returns the attempts used."""
    rng = np.random.default_rng(seed)
    for attempt in range(1, max_attempts + 1):
        items = cell.world.items_in_bin(pick_bin)
        if not items:
            return attempt - 1
        if rng.random() < 0.25:
            target = items[int(rng.integers(len(items)))]
        else:
            target = min(items, key=lambda it: best_spot(cell, it.index, rng, tries=8)[1])
        pick_to(cell, target.index, place_bin, rng)
    return max_attempts
