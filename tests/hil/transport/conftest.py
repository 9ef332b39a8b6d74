"""Shared by the transport tests: ``peer``, the module of ``bus_peer.py`` (a script beside the
tests, run as a child process by them; loaded by path, it is not a package on the path)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Any

HERE = Path(__file__).resolve().parent


def _load_peer() -> ModuleType:
    spec = importlib.util.spec_from_file_location("hil_tests_bus_peer", HERE / "bus_peer.py")
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


peer: Any = _load_peer()
