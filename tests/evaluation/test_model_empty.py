"""Model-based empty-bin detection (issue 15): where a model is promoted, the "depth" criterion reads its z-hat,
so mirrored and transparent items the sensor misses do not make a full bin look empty.

The sim cell's structured-light model gives a chrome ball or a mirror tile holes and the depth of the
reflected path (beyond the floor), so the sensor's check calls such a bin empty; a model that predicts the
true surface (here an oracle: the frame's ground-truth depth, with noise) does not."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from cell.config import ConfigError, parse_config
from cell.evaluation.empty_eval import false_empty_rates, ground_truth_oracle
from conftest import ROOT, instant_dict, sim_dict


def items_of(tmp_path, classes: tuple[str, ...]):
    """An item library of the adversarial set's items of these optical classes."""
    lib = yaml.safe_load((ROOT / "config" / "items" / "adversarial.yaml").read_text())
    lib["items"] = [it for it in lib["items"] if it.get("optical") in classes]
    path = tmp_path / f"{'_'.join(classes)}.yaml"
    path.write_text(yaml.safe_dump(lib))
    return path


def sim_cfg(tmp_path, items):
    d = copy.deepcopy(sim_dict())
    d["sim"]["items"] = [str(items)]
    d["cell"]["data_dir"] = str(tmp_path / "data")
    return parse_config(d, "sim")


def test_mirrored_items_look_empty_to_the_sensor_but_not_to_the_model(tmp_path):
    cfg = sim_cfg(tmp_path, items_of(tmp_path, ("mirror",)))
    r = false_empty_rates(cfg, ground_truth_oracle(noise=0.002, seed=1), n_bins=6, items_per_bin=2, seed=4, empty_bins=3)
    assert (r["n_full"], r["n_empty"]) == (6, 3)
    assert r["sensor"]["false_empty"] >= 0.5  # most full bins look empty to the sensor...
    assert r["model"]["false_empty"] == 0.0  # ...none to the model
    # A truly empty bin is empty for both, the model's noise (2 mm against a 10 mm tolerance) included.
    assert r["sensor"]["false_full"] == 0.0 and r["model"]["false_full"] == 0.0


def test_the_measure_counts_a_noisy_models_empty_bins_as_false_full(tmp_path):
    """The other error: a model whose z-hat scatters by 2 cm (twice the tolerance) calls empty bins full."""
    cfg = sim_cfg(tmp_path, items_of(tmp_path, ("mirror",)))
    r = false_empty_rates(cfg, ground_truth_oracle(noise=0.02, seed=2), n_bins=1, items_per_bin=2, seed=4, empty_bins=2)
    assert r["model"]["false_full"] == 1.0 and r["model"]["false_full_n"] == 2
    assert r["sensor"]["false_full"] == 0.0


class Flat:
    """A stand-in model predicting a given offset from the sensor's depth (negative: nearer, an item)."""

    def __init__(self, offset: float):
        self.offset = offset

    def predict(self, rgb, depth):
        return depth + self.offset, np.full(depth.shape, 1e-6)


def with_empty_bin(loop, **empty_bin):
    loop.cfg = loop.cfg.model_copy(update={"empty_bin": loop.cfg.empty_bin.model_copy(update=empty_bin)})


def test_the_loop_decides_by_the_model_when_one_is_promoted(loop):
    loop.hw.arm.world.items["A"] = []  # the sensor sees an empty pick bin
    events = loop.events
    with_empty_bin(loop, detection="depth")  # auto source
    assert loop.check_empty(loop.capture())  # no model: the sensor decides
    loop.use_model(Flat(-0.05), "v7")  # the model sees something 5 cm above the floor everywhere
    assert not loop.check_empty(loop.capture())
    assert [k["source"] for e, k in events if e == "empty_source"] == ["sensor", "model"]
    assert [k for e, k in events if e == "empty_source"][-1]["model"] == "v7"
    with_empty_bin(loop, detection="depth", source="sensor")
    assert loop.check_empty(loop.capture())
    empties = [k for e, k in events if e == "bin_empty"]
    assert [k["source"] for k in empties] == ["sensor", "sensor"] and empties[0]["raised_fraction"] == 0.0
    with_empty_bin(loop, detection="depth", source="model")
    loop.use_model(Flat(0.0), "v8")  # the model agrees the bin is empty
    assert loop.check_empty(loop.capture()) and events[-1][1]["source"] == "model"


def test_with_auto_a_poor_model_cannot_empty_a_bin_the_sensor_sees_items_in(loop):
    """A model that puts everything on the floor (a poorly trained one) over a full bin: with auto the sensor's
    items veto its "empty", so the loop does not swap bins for ever; with empty_bin.source model it decides alone."""
    class Floor:
        def __init__(self, frame_depth):
            self.floor = float(np.nanmax(frame_depth))

        def predict(self, rgb, depth):
            return np.full(depth.shape, self.floor, np.float32), np.full(depth.shape, 1e-6, np.float32)

    frame = loop.capture()
    with_empty_bin(loop, detection="depth")
    assert not loop.check_empty(frame)  # the sensor sees the items
    loop.use_model(Floor(frame.depth), "poor")
    assert not loop.check_empty(loop.capture())
    with_empty_bin(loop, detection="depth", source="model")
    assert loop.check_empty(loop.capture())


def test_empty_source_model_without_a_model_falls_back_to_the_sensor_with_one_event(loop):
    loop.hw.arm.world.items["A"] = []
    with_empty_bin(loop, detection="depth", source="model")
    assert loop.check_empty(loop.capture()) and loop.check_empty(loop.capture())
    assert [e for e, _ in loop.events].count("empty_source_fallback") == 1
    assert [k["source"] for e, k in loop.events if e == "bin_empty"] == ["sensor", "sensor"]


def test_failures_alone_never_asks_the_model(loop):
    class Refuses:
        def predict(self, rgb, depth):
            raise AssertionError("the failures criterion needs no depth")

    loop.use_model(Refuses(), "v1")
    with_empty_bin(loop, detection="failures")
    assert not loop.check_empty(loop.capture())
    assert not any(e == "model_predict_failed" for e, _ in loop.events)


def test_empty_source_is_validated(tmp_path):
    d = instant_dict(tmp_path / "data")
    assert parse_config(d, "defaults").empty_bin.source == "auto"
    assert parse_config({**d, "empty_bin": {**d["empty_bin"], "source": "model"}}, "ok").empty_bin.source == "model"
    with pytest.raises(ConfigError, match="empty_bin.source"):
        parse_config({**d, "empty_bin": {**d["empty_bin"], "source": "camera"}}, "bad")
