"""Arguments and helpers shared by the commands that run a scenario on a bus."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from hil.core.config import (
    MAX_DURATION_S,
    BusConfig,
    Scenario,
    Variant,
    default_scenario_path,
    load_bus_config,
    load_scenario,
)
from hil.core.errors import ConfigError
from hil.transport.bus import LOCKSTEP_POLL_US

__all__ = [
    "add_after_argument",
    "add_bus_config_argument",
    "add_cpu_argument",
    "add_recording_arguments",
    "add_scenario_arguments",
    "bus_config_of",
    "install_stop_handlers",
    "select_variant",
    "setup_logging",
    "start_child",
    "wait_for_file",
]

#: how often ``--after`` looks for its file (s): the latency it adds to a run's start
AFTER_POLL_S = 0.005

log = logging.getLogger("hil.commands")


def add_scenario_arguments(p: argparse.ArgumentParser, *, default: str = "motor_step") -> None:
    p.add_argument(
        "scenario", nargs="?", type=Path, help=f"scenario file (default: scenarios/{default}.toml)"
    )
    p.add_argument(
        "--bus",
        help="INTERFACE:CHANNEL (default: socketcan:vcan0 where available, else loopback:hil)",
    )
    p.add_argument(
        "--mode",
        choices=("realtime", "lockstep"),
        default="lockstep",
        help="clock (default: lockstep)",
    )
    p.add_argument(
        "--poll-us",
        type=float,
        default=LOCKSTEP_POLL_US,
        help="lockstep: poll the bus this long for the other side's answer before sleeping "
        f"(µs; 0 sleeps at once; default {LOCKSTEP_POLL_US:g}): spares a process wake-up per "
        "exchange, at the cost of a busy CPU while it polls",
    )
    p.add_argument("--variant", help="scenario variant (default: the first)")
    p.add_argument("--duration", type=float, help="override control.duration_s (s)")
    p.add_argument("--rate", type=float, help="override control.rate_hz (Hz)")
    p.set_defaults(default_scenario=default)


def select_variant(args: argparse.Namespace) -> tuple[Scenario, Variant]:
    """Load the scenario and pick the variant, with the command line's overrides applied."""
    scenario = load_scenario(args.scenario or default_scenario_path(args.default_scenario))
    names = [v.name for v in scenario.variants]
    if args.variant is None:
        variant = scenario.variants[0]
    elif args.variant in names:
        variant = scenario.variants[names.index(args.variant)]
    else:
        raise ConfigError(f"--variant {args.variant!r}: {scenario.path} has {', '.join(names)}")
    control = variant.control
    if not 0 <= args.poll_us <= 1e6:
        raise ConfigError(f"--poll-us (={args.poll_us}) must be in [0, 1e6] µs")
    if args.rate is not None:
        if not 1 <= args.rate <= 20000:
            raise ConfigError(f"--rate (={args.rate}) must be in [1, 20000] Hz")
        control = dataclasses.replace(control, rate_hz=args.rate)
        if variant.plant.max_step > control.period_s:
            raise ConfigError(
                f"--rate (={args.rate}): plant.max_step (={variant.plant.max_step} s) of "
                f"{scenario.path} must be at most one control period ({control.period_s} s)"
            )
    if args.duration is not None:
        # at least one control period, at most an hour (NaN and inf fail both)
        if not control.period_s <= args.duration <= MAX_DURATION_S:
            raise ConfigError(
                f"--duration (={args.duration}) must be in [{control.period_s:g}, "
                f"{MAX_DURATION_S:g}] s (one control period at {control.rate_hz:g} Hz, an hour)"
            )
        control = dataclasses.replace(control, duration_s=args.duration)
    elif args.rate is not None and control.duration_s < control.period_s:
        raise ConfigError(
            f"--rate (={args.rate}): control.duration_s (={control.duration_s} s) of "
            f"{scenario.path} is shorter than one control period"
        )
    return scenario, dataclasses.replace(variant, control=control)


def install_stop_handlers() -> threading.Event:
    """SIGINT and SIGTERM set the returned event (a clean shutdown, exit 0).

    Under ``hil run``'s supervisor SIGINT stays ignored (the supervisor stops its children in
    order) and a SIGTERM that comes from the supervisor's death also arms the orphan's exit
    (:func:`hil.processes.supervisor.arm_orphan_exit`).
    """
    from hil.processes.supervisor import arm_orphan_exit, supervised

    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()
        arm_orphan_exit()

    if supervised() is None:
        signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def setup_logging(role: str) -> None:
    """One line per event on stderr, prefixed by the process's role; canopen's chatter off."""
    logging.basicConfig(level=logging.INFO, format=f"{role}: %(levelname)s %(message)s")
    logging.getLogger("canopen").setLevel(logging.WARNING)
    logging.getLogger("can").setLevel(logging.WARNING)


def add_recording_arguments(p: argparse.ArgumentParser) -> None:
    """``--rrd``, ``--recording-id``, ``--viewer``: this process's part of the run's recording."""
    p.add_argument("--rrd", type=Path, help="write this process's rerun recording here (.rrd)")
    p.add_argument(
        "--recording-id",
        help="rerun recording id shared by the run's processes (default: a new one)",
    )
    p.add_argument(
        "--viewer",
        metavar="URL",
        help="also stream the recording live to a rerun viewer (rerun+http://127.0.0.1:PORT/proxy)",
    )


def start_child(
    args: argparse.Namespace, role: str
) -> tuple[threading.Event, Scenario, Variant, Any]:
    """What every bus process does first: logging under its role, the stop signals, the scenario
    variant (with overrides) and the bus spec (``--bus`` or the default)."""
    from hil.transport.bus import BusSpec, default_bus_spec

    setup_logging(role)
    if getattr(args, "cpu", None) is not None:
        from hil.processes.clock import pin_to_cpu

        pin_to_cpu(args.cpu)
    stop = install_stop_handlers()
    scenario, variant = select_variant(args)
    spec = BusSpec.parse(args.bus) if args.bus else default_bus_spec()
    return stop, scenario, variant, spec


def add_cpu_argument(p: argparse.ArgumentParser) -> None:
    """``--cpu N``: the process runs on CPU N only, its threads too (``hil run --pin auto``
    puts a polling lockstep run's emulator and controller on two CPUs of their own, where it
    may run on two or more)."""
    p.add_argument(
        "--cpu",
        type=int,
        metavar="N",
        help="run on CPU N only, threads included (hil run gives a polling lockstep run's "
        "emulator and controller a CPU each, where it has two or more: they poll the bus, and "
        "one moving onto the other's CPU costs both)",
    )


def add_after_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--after FILE``: the process gets ready (imports, models) at once, then waits for
    ``FILE`` before ``what`` (``hil run`` starts its three processes at once this way)."""
    p.add_argument(
        "--after",
        type=Path,
        metavar="FILE",
        help=f"get ready at once, then wait for FILE to exist before {what} (hil run starts its "
        "three processes at once, each waiting for the one before's ready file)",
    )


def wait_for_file(path: Path | None, stop: threading.Event) -> bool:
    """``--after``: wait until ``path`` exists (True; at once when None) or ``stop`` is set
    (False, and logged: a signal came first, the process is to exit having done nothing)."""
    while path is not None and not path.exists():
        if stop.wait(AFTER_POLL_S):
            log.info("stopped before %s existed", path)
            return False
    return True


def add_bus_config_argument(p: argparse.ArgumentParser) -> None:
    """``--bus-config FILE``: the bus file both sides share (its ``[bus]`` table)."""
    p.add_argument(
        "--bus-config",
        type=Path,
        metavar="FILE",
        help="the bus file (a TOML [bus] table: master_node_id, bitrate, nodes, heartbeat_ms, "
        "identity, on_master_loss, limits, zero_offset, enable_torque_limit); default: the "
        "scenario's [bus] table, else the bench's",
    )


def bus_config_of(args: argparse.Namespace, scenario: Scenario) -> BusConfig:
    """The run's bus file: ``--bus-config FILE``, else the scenario's ``[bus]``, else the
    bench's defaults (see :class:`hil.core.config.BusConfig`)."""
    path = getattr(args, "bus_config", None)
    if path is not None:
        return load_bus_config(path)
    return scenario.bus if scenario.bus is not None else BusConfig()
