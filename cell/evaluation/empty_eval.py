"""How often the empty-bin check is wrong, by the sensor's depth and by a model's (issue 15).

A transparent or mirrored item gives the depth sensor holes or the depth of what lies behind (or beyond) it,
so a bin holding only such items can look empty to a check that reads the sensor: the cell then swaps bins
and pokes an empty one. `false_empty_rates` drops seeded piles into the simulated pick bin, renders a frame
with the arm out of view, and asks `cell.policy.EmptyBinDetector` (the loop's settings) once with the
sensor's depth and once with the model's z-hat. Used by the tests (with `ground_truth_oracle`) and by a
bench script (with a trained `model.inference.Predictor`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cell.depth_model import predict_frame
from cell.policy import EmptyBinDetector
from cell.safety import SafetyLimits
from drivers.base import Frame


def ground_truth_oracle(noise: float = 0.0, seed: int = 0) -> Callable[[Frame], tuple[np.ndarray, np.ndarray]]:
    """A stand-in model that knows the truth: frame -> (z, var), the sim frame's ground-truth depth plus
    Gaussian noise of `noise` m (seeded), with variance noise^2."""
    rng = np.random.default_rng(seed)

    def predict(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        gt = np.asarray(frame.ground_truth["depth"], np.float32)
        z = gt + rng.normal(0.0, noise, gt.shape).astype(np.float32) if noise > 0 else gt
        return z, np.full(gt.shape, noise ** 2, np.float32)

    return predict


def false_empty_rates(cfg, predictor, n_bins: int, items_per_bin: int, seed: int = 0,
                      empty_bins: int | None = None) -> dict:
    """Both detectors on `n_bins` piles of `items_per_bin` items (of `cfg.sim.items`) and `empty_bins`
    (default `n_bins`) truly empty bins, in the simulated cell of `cfg` (a sim camera).

    `predictor`: a model (anything with `predict(rgb, depth) -> (z, var)`) or a function frame -> (z, var)
    (`ground_truth_oracle`). Returns, per detector ("sensor", "model"): `false_empty`, the share of bins
    holding items that it calls empty, and `false_full`, the share of empty bins it calls not empty (with
    the counts), and `n_full`/`n_empty`, the bins each share is over. A pile whose items all came to rest
    outside the bin counts as an empty bin."""
    from sim_drivers.build import build_sim_cell

    cell = build_sim_cell(cfg)
    cell.camera.joints = None  # the arm is not drawn: parked out of view, the check sees the bins alone
    world, box, T = cell.world, SafetyLimits(cfg).bins["A"], cfg.camera.T_base_cam.matrix()
    detector = EmptyBinDetector(cfg.policy.empty_depth_tolerance, cfg.policy.wall_margin)
    calls = {"sensor": {"empty_full": 0, "full_empty": 0}, "model": {"empty_full": 0, "full_empty": 0}}
    n_full = n_empty = 0
    counts = [items_per_bin] * n_bins + [0] * (n_bins if empty_bins is None else empty_bins)
    for k, n in enumerate(counts):
        world.reset("A", seed=[seed, k], n=n)
        frame = cell.camera.read()
        if hasattr(predictor, "predict"):
            z = predict_frame(predictor, frame, None).z
        else:
            z = np.asarray(predictor(frame)[0], np.float32)
        full = any(world.bins["A"].contains(world.item_position(it.index))[0] for it in world.items)
        n_full, n_empty = n_full + full, n_empty + (not full)
        for name, depth in (("sensor", frame.depth), ("model", z)):
            said_empty = detector.is_empty(frame, box, T, depth)
            calls[name]["empty_full" if full else "full_empty"] += int(said_empty if full else not said_empty)
    return {"n_full": n_full, "n_empty": n_empty, "items_per_bin": items_per_bin,
            **{name: {"false_empty": c["empty_full"] / n_full if n_full else None, "false_empty_n": c["empty_full"],
                      "false_full": c["full_empty"] / n_empty if n_empty else None, "false_full_n": c["full_empty"]}
               for name, c in calls.items()}}
