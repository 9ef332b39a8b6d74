"""``hil bus``: which CAN transports this machine offers, and why not the others."""

from __future__ import annotations

import argparse
import json
from typing import Any

from hil.transport.bus import available_transports, default_bus_spec

__all__ = ["register", "run"]


def register(subparsers: Any, name: str, help_text: str) -> None:
    """Add the ``bus`` sub-command."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        name, help=help_text, description=help_text
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the transports; exit 0 when at least one is available, else 1."""
    transports = available_transports()
    default = default_bus_spec()
    if args.json:
        print(
            json.dumps(
                {
                    "default": str(default),
                    "transports": [
                        {
                            "name": t.name,
                            "available": t.available,
                            "reason": t.reason,
                            "channels": list(t.channels),
                            "hint": t.hint,
                        }
                        for t in transports
                    ],
                },
                indent=2,
            )
        )
    else:
        for t in transports:
            print(f"{t.name:<10} {'yes' if t.available else 'no ':<4} {t.reason}")
            if t.hint:
                print(f"{'':<15} to enable: {t.hint}")
        print(f"default bus: {default}  (give another with --bus INTERFACE:CHANNEL)")
        print(
            "parallel runs: `hil run` picks a loopback channel of its own per run; on SocketCAN "
            "give each parallel run its own interface (vcan0, vcan1, ...)"
        )
    return 0 if any(t.available for t in transports) else 1
