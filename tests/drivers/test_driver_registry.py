"""The table of driver kinds (drivers.registry): what it refuses to register."""

import pytest

from drivers.config import URArmSection
from drivers.registry import kinds, register


def test_register_refuses_a_section_of_another_kind():
    with pytest.raises(ValueError, match=r"URArmSection.kind must be Literal\['robotiq'\]"):
        register("arm", "robotiq", URArmSection, lambda p: None)
    assert "robotiq" not in kinds("arm")


def test_register_refuses_an_unknown_role():
    with pytest.raises(ValueError, match="unknown driver role 'tool'"):
        register("tool", "ur", URArmSection, lambda p: None)
