"""The offline run's results kept by content: a second ``hil run`` of the same variant with the
same code reuses them instead of running the offline run again.

The offline run (model in the loop, no bus) is a pure function of the variant (fault-free) and of
the bench's code: the same inputs give the same trace. It runs before the bus run, in series, so
on a 10 s gymnast run it is some 2 s of the command's time, every time, for the same figures. The
cache key (:func:`offline_key`) is the SHA-256 of

- the scenario as :func:`hil.processes.offline.simulate` gets it (its ``repr``: its name and
  path, its spec, and the variant's every parameter, the duration and rate as given on the
  command line, faults left out: the offline run is fault-free),
- the bytes of the controller's file where a law is a user's (``controller.class =
  "file.py:Class"``),
- the bytes of every source and data file of the bench's packages (``hil``, ``drives``,
  ``plant_emulator``, ``controllers``), and the versions of Python and of the numerical libraries,

so an edit of the scenario, of a user's law or of the bench itself is a new key. Kept are the
files the offline run leaves in a run directory (:data:`CACHED_FILES`), byte for byte; the trace's
per-cycle compute times and the report's wall time are those of the run that filled the entry
(it says so: ``offline_cache`` in ``run.json``).

Where: ``$HIL_CACHE_DIR/offline``, else ``$XDG_CACHE_HOME/hil/offline``, else
``~/.cache/hil/offline``; at most :data:`MAX_ENTRIES` entries (the least recently used go).
``hil run --no-offline-cache`` neither reads nor fills it. An entry is written in a temporary
folder and renamed into place, so a reader never sees half of one; a cache that cannot be read
or written is skipped (the offline run runs), never an error of the run.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

from hil.core.config import Scenario
from hil.results.rundir import OFFLINE_REFERENCE, OFFLINE_REPORT, OFFLINE_TRACE

__all__ = [
    "CACHED_FILES",
    "MAX_ENTRIES",
    "cache_dir",
    "code_digest",
    "discard",
    "fetch",
    "offline_key",
    "store",
]

#: the run directory's files of the offline run an entry holds
CACHED_FILES = (OFFLINE_REPORT, OFFLINE_TRACE, OFFLINE_REFERENCE)
#: entries kept (a 10 s gymnast entry is about 1.6 MB)
MAX_ENTRIES = 32
#: the bench's packages, whose files are part of the key
_PACKAGES = ("hil", "drives", "plant_emulator", "controllers")
_SUFFIXES = frozenset({".py", ".eds", ".toml", ".json", ".dbc"})
_LIBRARIES = ("numpy", "scipy", "numba", "filterpy")
_ROOT = Path(__file__).resolve().parents[2]


def cache_dir() -> Path:
    """The folder of the offline cache (see the module docstring); not created here."""
    base = os.environ.get("HIL_CACHE_DIR")
    if base:
        return Path(base) / "offline"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hil" / "offline"


def code_digest(root: Path = _ROOT) -> str:
    """SHA-256 of the bench's own files (names and bytes, in a fixed order) and of the
    versions of Python and the numerical libraries."""
    h = hashlib.sha256()
    h.update(sys.version.encode())
    for lib in _LIBRARIES:
        try:
            h.update(f"{lib}={metadata.version(lib)};".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{lib}=none;".encode())
    for package in _PACKAGES:
        for path in sorted((root / package).rglob("*")):
            if path.suffix in _SUFFIXES and "__pycache__" not in path.parts and path.is_file():
                h.update(str(path.relative_to(root)).encode() + b"\0")
                h.update(path.read_bytes())
                h.update(b"\0")
    return h.hexdigest()


def offline_key(scenario: Scenario, *, code: str | None = None) -> str:
    """The cache key of the offline run of ``scenario`` (as :func:`hil.processes.offline.simulate`
    gets it: every variant it holds runs); ``code`` is :func:`code_digest` (computed when not
    given)."""
    h = hashlib.sha256()
    h.update((code if code is not None else code_digest()).encode())
    h.update(repr(scenario).encode())
    for variant in scenario.variants:
        cls, base = variant.controller.cls, variant.controller.base_dir
        if ":" in cls:  # a user's law: its file is part of what runs
            file = Path(cls.rsplit(":", 1)[0])
            if not file.is_absolute() and base is not None:
                file = base / file
            try:
                h.update(file.read_bytes())
            except OSError:
                h.update(b"unreadable")
    return h.hexdigest()


def fetch(key: str, out: Path, *, root: Path | None = None) -> bool:
    """Copy entry ``key``'s files into the run directory ``out``; False (nothing copied, or what
    was removed again) where there is no complete entry."""
    entry = (root or cache_dir()) / key
    copied: list[Path] = []
    try:
        for name in CACHED_FILES:
            copied.append(out / name)
            shutil.copyfile(entry / name, out / name)
        with contextlib.suppress(OSError):
            os.utime(entry)  # recently used
    except OSError:
        for path in copied:
            with contextlib.suppress(OSError):
                path.unlink()
        return False
    return True


def discard(key: str, *, root: Path | None = None) -> None:
    """Remove entry ``key`` (one that does not read back: the next :func:`store` fills it)."""
    shutil.rmtree((root or cache_dir()) / key, ignore_errors=True)


def store(key: str, out: Path, *, root: Path | None = None) -> bool:
    """Keep the offline run's files of run directory ``out`` as entry ``key`` (then trim the
    cache to :data:`MAX_ENTRIES`); False where the cache could not be written."""
    base = root or cache_dir()
    entry = base / key
    try:
        base.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{key[:16]}.", dir=base))
        try:
            for name in CACHED_FILES:
                shutil.copyfile(out / name, tmp / name)
            os.rename(tmp, entry)  # atomic: a reader sees all of an entry or none of it
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
            return entry.is_dir()  # another run may have stored the same entry meanwhile
        _trim(base)
    except OSError:
        return False
    return True


def _trim(base: Path) -> None:
    """The least recently used entries past :data:`MAX_ENTRIES` removed, and the temporary
    folders of writers that died (an hour old)."""
    entries = []
    now = time.time()
    for p in base.iterdir():
        with contextlib.suppress(OSError):
            if not p.is_dir():
                continue
            mtime = p.stat().st_mtime
            if not p.name.startswith("."):
                entries.append((mtime, p))
            elif now - mtime > 3600:
                shutil.rmtree(p, ignore_errors=True)
    entries.sort(reverse=True)
    for _, p in entries[MAX_ENTRIES:]:
        shutil.rmtree(p, ignore_errors=True)
