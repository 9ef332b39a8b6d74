"""Reading a TOML file of the bench (a scenario, a bus file, a fault plan) with one kind of error.

Every reader says what is wrong and where: ``<label>: <what> not found``, ``<label>: cannot read
<what>: <why>``, ``<label>: not valid TOML: <line and column>``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["read_toml"]


def read_toml(path: Path, what: str, label: str | None = None) -> dict[str, Any]:
    """The parsed TOML document at ``path``.

    Parameters
    ----------
    path : Path
        The file.
    what : str
        What the file is, for the messages ("scenario file", "bus file", "fault plan").
    label : str, optional
        How the messages name the file (default: its path).

    Raises
    ------
    ConfigError
        The file is missing or unreadable, or not TOML.
    """
    where = str(path) if label is None else label
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{where}: {what} not found") from None
    except OSError as err:
        raise ConfigError(f"{where}: cannot read {what}: {err}") from err
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{where}: not valid TOML: {err}") from err
