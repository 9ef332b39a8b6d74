"""The mechanisms a scenario may name are one list (``hil.core.config.MECHANISMS``): each entry's
model class exists and has the number of actuated coordinates the loader checks drives against."""

from __future__ import annotations

import importlib

import pytest

from hil.core.config import MECHANISMS
from plant_emulator.mechanisms.base import Mechanism


@pytest.mark.parametrize("name", sorted(MECHANISMS))
def test_every_registered_mechanism_is_a_model_with_the_registered_actuation(name: str) -> None:
    entry = MECHANISMS[name]
    module, _, cls = entry.model.partition(":")
    model = getattr(importlib.import_module(module), cls)
    assert issubclass(model, Mechanism)
    assert len(model().actuated) == entry.actuated
