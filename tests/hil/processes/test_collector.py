"""The cyclic garbage collector around a lockstep loop: the objects alive as the loop begins are
frozen (out of the collector's sight: a full collection in the loop then scans only what the
loop made, where one of everything start-up left held the emulator's loop for ~100 ms), the
collector stays on for what the loop makes, and the end of the loop thaws them."""

from __future__ import annotations

import gc
import threading
import uuid

import can

from hil.core.config import load_scenario
from hil.processes.clock import freeze_collector, restore_settings
from hil.processes.emulator import Emulator

from .conftest import MOTOR_STEP


def test_freeze_collector_freezes_what_is_alive_and_leaves_the_collector_on() -> None:
    before = gc.get_freeze_count()
    alive = [[i] for i in range(1000)]  # lists: objects the collector tracks
    settings = freeze_collector()
    try:
        assert settings.gc_frozen
        assert not settings.gc_disabled
        assert gc.get_freeze_count() >= before + len(alive)
        assert gc.isenabled()
        assert settings.as_dict()["gc_frozen"] is True
    finally:
        restore_settings(settings)
    assert gc.get_freeze_count() == 0
    assert gc.isenabled()


def test_a_lockstep_emulator_serves_with_start_up_frozen_and_thaws_at_the_end() -> None:
    variant = load_scenario(MOTOR_STEP).variants[0]
    seen: dict[str, object] = {}
    stop = threading.Event()

    def ready() -> None:  # called by run() once it serves the bus
        seen["frozen"], seen["enabled"] = gc.get_freeze_count(), gc.isenabled()
        stop.set()

    with can.Bus(interface="virtual", channel=f"collector-{uuid.uuid4().hex}") as bus:
        emu = Emulator(variant, bus, "lockstep")
        emu.run(stop, on_ready=ready)
    assert isinstance(seen["frozen"], int)
    assert seen["frozen"] > 0
    assert seen["enabled"] is True
    assert emu.settings.gc_frozen
    assert not emu.settings.gc_disabled
    assert gc.get_freeze_count() == 0
