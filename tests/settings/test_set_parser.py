"""`--set KEY=VALUE`: one parser (settings.yaml_read.parse_set) for `cell train`, `python -m model.train` and
`cell benchmark`."""

import json

import pytest

from model.config import TrainConfig
from model.train_args import build_parser, command_line
from settings.errors import ConfigError
from settings.yaml_read import parse_set


def test_what_command_line_writes_reads_back_as_the_same_settings():
    cfg = TrainConfig.from_dict({"epochs": 3, "lr": 3e-3, "pretrained": None, "image_size": 32})
    args = build_parser().parse_args(["--data", "d"])
    argv = command_line(args, cfg)
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    assert TrainConfig.from_dict(parse_set(sets)) == cfg


@pytest.mark.parametrize(("item", "value"), [("lr=3e-3", 0.003), ("amp=true", True), ("pretrained=null", None),
                                             ("pretrained=", None), ("pretrained=w/r101.pt", "w/r101.pt"),
                                             ("epochs=5", 5), ("t=1:30", "1:30"), ("x=[1, 2]", [1, 2]),
                                             ("s=" + json.dumps("a b"), "a b")])
def test_a_value_is_read_as_yaml(item, value):
    key = item.partition("=")[0]
    assert parse_set([item]) == {key: value}


@pytest.mark.parametrize("item", ["epochs", "=5", "x=[1, 2", "x=&a 1"])
def test_a_bad_item_is_one_line_naming_it(item):
    with pytest.raises(ConfigError) as err:
        parse_set([item])
    assert "--set" in str(err.value) and "\n" not in str(err.value)
