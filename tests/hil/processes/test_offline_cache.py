"""The offline cache (:mod:`hil.processes.offline_cache`): its key, its entries, and ``hil run``
reusing the offline run's results (byte for byte) where the variant and the code are the same."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hil.core.config import load_scenario
from hil.processes import offline_cache as cache
from hil.results.rundir import OFFLINE_REPORT, OFFLINE_TRACE

REPO = Path(__file__).resolve().parents[3]
SCENARIOS = REPO / "scenarios"


def _alone(path: Path, **control: Any) -> Any:
    """The scenario as ``hil run`` hands it to the offline run: its first variant, faults off."""
    s = load_scenario(path)
    v = s.variants[0]
    v = dataclasses.replace(v, faults=(), control=dataclasses.replace(v.control, **control))
    return dataclasses.replace(s, variants=(v,))


def test_the_key_follows_the_variant_the_code_and_a_users_law(tmp_path: Path) -> None:
    code = cache.code_digest()
    motor = _alone(SCENARIOS / "motor_step.toml")
    assert cache.offline_key(motor, code=code) == cache.offline_key(motor, code=code)
    assert cache.offline_key(motor, code=code) != cache.offline_key(
        _alone(SCENARIOS / "motor_step.toml", duration_s=0.3), code=code
    )
    assert cache.offline_key(motor, code=code) != cache.offline_key(motor, code="other code")
    # a user's law: an edit of its file is a new key, the scenario unchanged
    for name in ("joint_pd.toml", "joint_pd.py"):
        shutil.copy(REPO / "examples" / name, tmp_path / name)
    user = _alone(tmp_path / "joint_pd.toml")
    before = cache.offline_key(user, code=code)
    law = tmp_path / "joint_pd.py"
    law.write_text(law.read_text() + "\n# edited\n")
    assert cache.offline_key(user, code=code) != before


def test_the_code_digest_covers_the_benchs_files(tmp_path: Path) -> None:
    for package in ("hil", "drives", "plant_emulator", "controllers"):
        (tmp_path / package).mkdir()
        (tmp_path / package / "a.py").write_text("x = 1\n")
    before = cache.code_digest(tmp_path)
    (tmp_path / "drives" / "a.py").write_text("x = 2\n")
    assert cache.code_digest(tmp_path) != before
    (tmp_path / "drives" / "a.py").write_text("x = 1\n")
    assert cache.code_digest(tmp_path) == before
    (tmp_path / "controllers" / "drive.eds").write_text("[FileInfo]\n")
    assert cache.code_digest(tmp_path) != before


def _run_dir(path: Path, tag: bytes) -> Path:
    path.mkdir()
    for name in cache.CACHED_FILES:
        (path / name).write_bytes(tag + name.encode())
    return path


def test_an_entry_is_all_or_nothing_and_the_cache_is_trimmed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "cache"
    first = _run_dir(tmp_path / "first", b"1")
    assert cache.store("k1", first, root=root)
    out = tmp_path / "out"
    out.mkdir()
    assert cache.fetch("k1", out, root=root)
    for name in cache.CACHED_FILES:
        assert (out / name).read_bytes() == (first / name).read_bytes()
    # an entry missing a file is no entry: nothing of it stays in the run directory
    (root / "k1" / OFFLINE_TRACE).unlink()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert not cache.fetch("k1", empty, root=root)
    assert list(empty.iterdir()) == []
    assert not cache.fetch("no such key", empty, root=root)
    # the least recently used go past MAX_ENTRIES; a dead writer's folder goes after an hour
    monkeypatch.setattr(cache, "MAX_ENTRIES", 2)
    os.utime(root / "k1", (1.0, 1.0))
    dead = root / ".k9.dead"
    dead.mkdir()
    os.utime(dead, (1.0, 1.0))
    for i, key in enumerate(("k2", "k3", "k4")):
        assert cache.store(key, first, root=root)
        os.utime(root / key, (1000.0 + i, 1000.0 + i))
    assert cache.store("k5", first, root=root)
    assert sorted(p.name for p in root.iterdir()) == ["k4", "k5"]


def _run(hil_run: Callable[..., dict[str, Any]], out: Path, *args: str) -> dict[str, Any]:
    """A short motor step (the ``hil_run`` fixture: it must be ok), with what its ``run.json``
    says of the offline cache."""
    report = hil_run(
        *(str(SCENARIOS / "motor_step.toml"), "--duration", "0.3", "--out", str(out)),
        *("--plots", "none", "--no-recording", *args),
    )
    report["_offline_cache"] = json.loads((out / "run.json").read_text())["offline_cache"]
    return report


def test_a_second_run_takes_the_offline_results_from_the_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, hil_run: Callable[..., dict[str, Any]]
) -> None:
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "cache"))
    first = _run(hil_run, tmp_path / "first")
    assert first["_offline_cache"]["hit"] is False
    assert first["_offline_cache"]["stored"]
    second = _run(hil_run, tmp_path / "second")
    assert second["_offline_cache"] == {
        "key": first["_offline_cache"]["key"],
        "hit": True,
        "from": str(tmp_path / "cache" / "offline" / first["_offline_cache"]["key"]),
    }
    for name in cache.CACHED_FILES:
        assert (tmp_path / "second" / name).read_bytes() == (tmp_path / "first" / name).read_bytes()
    assert second["offline"] == first["offline"]  # the report's comparison, the same figures
    assert second["phases_s"]["offline"] < first["phases_s"]["offline"]
    # --no-offline-cache runs it again (the same trace: the offline run is deterministic, but
    # for its per-cycle compute times) and leaves the cache as it was
    third = _run(hil_run, tmp_path / "third", "--no-offline-cache")
    assert third["_offline_cache"] == {"key": None, "hit": False, "stored": False}
    assert len(list((tmp_path / "cache" / "offline").iterdir())) == 1
    a = json.loads((tmp_path / "first" / OFFLINE_REPORT).read_text())
    b = json.loads((tmp_path / "third" / OFFLINE_REPORT).read_text())
    assert a["metrics"] == b["metrics"]


def test_an_entry_that_does_not_read_is_run_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, hil_run: Callable[..., dict[str, Any]]
) -> None:
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "cache"))
    first = _run(hil_run, tmp_path / "first")
    key = first["_offline_cache"]["key"]
    trace = tmp_path / "cache" / "offline" / key / OFFLINE_TRACE
    trace.write_bytes(trace.read_bytes()[:100])  # cut short
    again = _run(hil_run, tmp_path / "again")
    assert again["_offline_cache"]["hit"] is False
    a = json.loads((tmp_path / "first" / OFFLINE_REPORT).read_text())
    b = json.loads((tmp_path / "again" / OFFLINE_REPORT).read_text())
    assert a["metrics"] == b["metrics"]
    assert again["_offline_cache"]["stored"]  # the bad entry replaced
    assert trace.read_bytes() == (tmp_path / "again" / OFFLINE_TRACE).read_bytes()
    assert _run(hil_run, tmp_path / "third")["_offline_cache"]["hit"] is True
