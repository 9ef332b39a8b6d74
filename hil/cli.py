"""The ``hil`` command line: one sub-command per module under :mod:`hil.commands`.

Each command module offers ``register(subparsers)`` (adds its parser and sets ``func``); the
modules are imported lazily by name so that ``hil bus`` does not pay for scipy and ``hil simulate``
does not pay for the bus.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from collections.abc import Sequence
from typing import NoReturn

from hil.core.errors import HilError

__all__ = ["COMMANDS", "console", "main"]

#: sub-command name -> (module under hil.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("simulate", "run a scenario offline (model in the loop, no bus)"),
    "bus": ("bus", "say which CAN transports this machine offers"),
    "record": ("record", "log every frame on a bus to a BLF/ASC file"),
    "emulate": ("emulate", "run the plant emulator: every drive of a scenario's plant on the bus"),
    "control": ("control", "run the controller process (CANopen master) against drives on the bus"),
    "check": ("check", "validate scenario files: every problem named with its key"),
    "run": ("run", "run a scenario over the bus: recorder, emulator and controller processes"),
    "report": ("report", "rebuild a run directory's report and plots from its files"),
    "dbc": ("dbc", "write a scenario's bus as a DBC file: every node's PDOs, scaled, with units"),
    "sweep": ("sweep", "run a grid of lockstep runs on Dask and find each axis's margin"),
    "vcan": ("vcan", "run a command with SocketCAN vcan interfaces, even on a kernel without CAN"),
}


def _build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil", description=__doc__.splitlines()[0] if __doc__ else None
    )
    # the entry point itself, for a command that runs others in processes forked from its own
    # (hil run's children: :class:`hil.processes.supervisor.Child`'s ``main``)
    parser.set_defaults(hil_main=main)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_text) in COMMANDS.items():
        if wanted is not None and name != wanted:
            sub.add_parser(name, help=help_text)
            continue
        mod = importlib.import_module(f"hil.commands.{module}")
        mod.register(sub, name, help_text)
    return parser


def console() -> NoReturn:
    """The ``hil`` command (its console script, ``python -m hil``): :func:`main`, then the
    process ends as soon as the command is done (:func:`hil.processes.supervisor.exit_now`:
    exit functions, streams flushed, no interpreter teardown, which a ``hil run`` waited for
    0.2-0.37 s after its last output). Where the command left threads running, or raised
    anything but ``SystemExit``, the interpreter ends as usual (threads waited for, the
    traceback and exit status Python gives)."""
    import threading

    from hil.processes.supervisor import exit_now

    try:
        code: int | str | None = main()
    except SystemExit as exc:
        code = exc.code
    if threading.active_count() > 1:  # a thread still running is waited for, as Python does
        sys.exit(code)
    if code is None:
        exit_now(0)
    if isinstance(code, int):  # a bool too, as Python takes it
        exit_now(int(code))
    sys.stderr.write(f"{code}\n")  # sys.exit("message"), or any other object: said, status 1
    exit_now(1)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hil`` console script; returns the process exit code."""
    from hil.processes.supervisor import join_supervisor, supervised

    join_supervisor()  # a child of ``hil run``: dies with it (nothing otherwise)
    try:
        return _main(argv)
    finally:
        if supervised() is not None:
            # the work is done: a SIGTERM from the supervisor now must not kill the process in
            # its teardown (Python restores the default action then), which would hide its exit
            # status (an emulator that failed, exit 2, would read as killed)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _main(argv: Sequence[str] | None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser(args_list)
    args = parser.parse_args(args_list)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args))
    except HilError as err:
        print(f"hil {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except OSError as err:  # a full disk, a folder that cannot be written: said, no traceback
        where = f": {err.filename}" if err.filename else ""
        print(f"hil {args.command}: error: {err.strerror or err}{where}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
