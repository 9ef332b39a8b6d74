"""Fixtures shared by the whole suite.

``no_leaked_processes`` (autouse) fails a test that leaves a child process of the test runner
behind: every test that starts an emulator, a controller or a recorder must stop it.

``offline_cache_of_the_session`` (autouse, session): ``HIL_CACHE_DIR`` in a folder of the
session, so the suite neither reads nor fills the user's offline cache.

``canopen_timeouts_follow_the_machine`` (autouse, session): canopen's waits for an answer (the SDO
answer, 0.3 s; BaseNode402's state and mode changes, 0.2-0.8 s) stretched by
:func:`hil.testing.timeout_scale`, so that a canopen master of a test waits on a slow machine
(the user-mode kernel of ``hil vcan``) in proportion to what it waits here.

Each test's time limit (pytest-timeout: ``timeout`` in pyproject.toml, or the test's own
``timeout`` mark) is stretched the same way, at most :data:`MAX_TEST_TIMEOUT_SCALE` times: a
``hil run`` that takes 10 s here takes a minute and more in that kernel.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from hil.testing import timeout_scale

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "scenarios"


def _children(pid: int) -> set[int]:
    found: set[int] = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.add(int(stat.parent.name))
    return found


#: canopen's waits for an answer (class attributes, s), stretched by the machine's slowness
_CANOPEN_TIMEOUTS = (
    (canopen.sdo.SdoClient, "RESPONSE_TIMEOUT"),
    *(
        (BaseNode402, name)
        for name in (
            "TIMEOUT_RESET_FAULT",
            "TIMEOUT_SWITCH_OP_MODE",
            "TIMEOUT_SWITCH_STATE_FINAL",
            "TIMEOUT_SWITCH_STATE_SINGLE",
            "TIMEOUT_CHECK_TPDO",
        )
    ),
)


#: a test's time limit is stretched by the machine's slowness, at most this many times
MAX_TEST_TIMEOUT_SCALE = 4.0


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    scale = min(MAX_TEST_TIMEOUT_SCALE, timeout_scale())
    try:
        default = float(config.getini("timeout") or 0.0)
    except (ValueError, TypeError):  # pytest-timeout not loaded (-p no:timeout)
        return
    if scale <= 1.0:
        return
    for item in items:
        own = item.get_closest_marker("timeout")
        limit = float(own.args[0]) if own is not None and own.args else default
        if limit > 0:
            item.add_marker(pytest.mark.timeout(limit * scale), append=False)


@pytest.fixture(autouse=True, scope="session")
def canopen_timeouts_follow_the_machine() -> Iterator[None]:
    defaults = [(cls, name, getattr(cls, name)) for cls, name in _CANOPEN_TIMEOUTS]
    scale = timeout_scale()
    for cls, name, default in defaults:
        setattr(cls, name, default * scale)
    yield
    for cls, name, default in defaults:
        setattr(cls, name, default)


@pytest.fixture(autouse=True, scope="session")
def offline_cache_of_the_session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The offline cache (:mod:`hil.processes.offline_cache`) of every ``hil run`` of the suite
    in a folder of the session, never the user's own (the processes inherit the variable)."""
    before = os.environ.get("HIL_CACHE_DIR")
    os.environ["HIL_CACHE_DIR"] = str(tmp_path_factory.mktemp("hil_cache"))
    yield
    if before is None:
        os.environ.pop("HIL_CACHE_DIR", None)
    else:
        os.environ["HIL_CACHE_DIR"] = before


@pytest.fixture(autouse=True)
def no_leaked_processes() -> Iterator[None]:
    before = _children(os.getpid())
    yield
    deadline = time.monotonic() + 3.0
    leaked = _children(os.getpid()) - before
    while leaked and time.monotonic() < deadline:
        time.sleep(0.05)
        leaked = _children(os.getpid()) - before
    if leaked:
        cmdlines = []
        for pid in sorted(leaked):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                cmd = "?"
            cmdlines.append(f"{pid}: {cmd.strip()}")
        pytest.fail("test leaked child processes:\n" + "\n".join(cmdlines))


@pytest.fixture
def scenarios_dir() -> Path:
    """The shipped scenarios folder (found from this file, never from the working directory)."""
    return SCENARIOS
