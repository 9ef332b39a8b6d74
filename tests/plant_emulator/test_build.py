"""The mechanisms a scenario may name (``hil.core.config.MECHANISMS``, with their actuated
coordinates) are the ones ``plant_emulator.build`` has models for, with the models' counts."""

from __future__ import annotations

import importlib

import pytest

from hil.core.config import MECHANISMS
from plant_emulator.build import MODELS
from plant_emulator.mechanisms.base import Mechanism


def test_the_loader_and_the_builder_know_the_same_mechanisms() -> None:
    assert list(MECHANISMS) == list(MODELS)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_model_has_the_actuation_the_loader_checks_drives_against(name: str) -> None:
    module, _, cls = MODELS[name].partition(":")
    model = getattr(importlib.import_module(module), cls)
    assert issubclass(model, Mechanism)
    assert len(model().actuated) == MECHANISMS[name]
