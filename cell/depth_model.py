"""The promoted model as the pick loop sees it: depth and its uncertainty for the frame in hand.

The daemon hot-loads each promoted model (`model.inference.Predictor`) into `PickLoop.predictor`; the loop
asks `PickLoop.prediction(frame)` once per frame and every consumer (the approach, the policy, the empty-bin
check) reads the same maps. Anything with `predict(rgb, depth) -> (z, var)` serves (tests use oracles).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.base import Frame


@dataclass(frozen=True)
class Prediction:
    z: np.ndarray  # (H, W) camera-frame depth the model predicts (where the cup stops), metres
    var: np.ndarray  # (H, W) its variance, m^2
    model: str | None  # the registry version (or a name) of the model that made it

    def at(self, u: float, v: float) -> tuple[float, float]:
        """(z-hat, sigma) at pixel (u, v), metres: nearest pixel, clipped into the image."""
        h, w = self.z.shape
        r, c = int(np.clip(round(v), 0, h - 1)), int(np.clip(round(u), 0, w - 1))
        return float(self.z[r, c]), float(np.sqrt(max(float(self.var[r, c]), 0.0)))


def frame_key(frame: Frame) -> tuple:
    return (frame.serial, frame.frame_number, float(frame.timestamp))


def predict_frame(predictor, frame: Frame, model: str | None) -> Prediction:
    z, var = predictor.predict(frame.rgb, frame.depth)
    z, var = np.asarray(z, np.float32), np.asarray(var, np.float32)
    if z.shape != frame.depth.shape or var.shape != frame.depth.shape:
        raise ValueError(f"model {model}: predicted maps {z.shape}/{var.shape} do not match the frame's {frame.depth.shape}")
    return Prediction(z, var, model)
