"""The supervisor of a bus run: starts, watches and stops the bench's processes.

``hil run`` starts three OS processes on one bus, each a ``hil`` sub-command whose command line
names its role: ``hil record`` (every frame into ``frames.blf``), ``hil emulate`` (the plant) and
``hil control`` (the controller); their command lines are ``hil run``'s
(:class:`hil.commands.run.RunPlan`), this module knows no command. It waits for the recorder
and the emulator to be on the bus before the controller starts, then watches all three: a child
that exits early, or a controller that makes no progress for ``hang_s`` seconds, stops the run.
The others are then shut down in order (controller, emulator, recorder: SIGTERM, then SIGKILL
after a grace period) and the run directory still gets its frames log and a report naming the
failure.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from hil.core.errors import HilError

__all__ = ["Child", "Supervisor"]


@dataclass
class Child:
    """One process of the run."""

    role: str
    argv: list[str]
    log: Path
    nice: int = 0
    #: the file the child writes once it is on the bus (None: nothing to wait for)
    ready_file: Path | None = None
    proc: subprocess.Popen[bytes] | None = None
    _log_file: IO[bytes] | None = None

    def start(self) -> None:
        self._log_file = self.log.open("wb")
        self.proc = subprocess.Popen(
            self.argv if self.nice == 0 else ["nice", "-n", str(self.nice), *self.argv],
            stdout=self._log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def stop(self, grace_s: float = 5.0) -> int | None:
        """SIGTERM, wait up to ``grace_s``, then SIGKILL; returns the exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        return self.proc.returncode

    def tail(self, lines: int = 8) -> str:
        try:
            text = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


class Supervisor:
    """Run the three processes of a bus run and watch them.

    Parameters
    ----------
    recorder, emulator, controller : Child
        The children, started in this order, each once the one before is ready (its
        ``ready_file`` exists); their command lines are the caller's (``hil run`` starts ``hil``
        sub-commands), the supervisor knows none.
    run_json : Path
        Written at the start with ``described`` and at the end with the outcome added, so the
        run directory describes itself.
    progress_file : Path
        ``cycles_done cycles_planned``, written by the controller as it goes.

    Attributes after :meth:`run`: ``failure`` (None, or a sentence naming what failed) and
    ``exit_codes`` (role -> status).
    """

    def __init__(
        self,
        recorder: Child,
        emulator: Child,
        controller: Child,
        *,
        run_json: Path,
        described: dict[str, object],
        progress_file: Path,
        hang_s: float = 2.0,
        ready_timeout_s: float = 30.0,
        progress: bool = False,
    ) -> None:
        self.recorder, self.emulator, self.controller = recorder, emulator, controller
        self.children = [recorder, emulator, controller]
        self.run_json = run_json
        self.described = dict(described)
        self.progress_file = progress_file
        self.hang_s = hang_s
        self.ready_timeout_s = ready_timeout_s
        self.show_progress = progress
        self.shutdown_s = 15.0
        self.failure: str | None = None
        self.exit_codes: dict[str, int | None] = {}

    def _flags(self) -> list[Path]:
        """The files the children signal through, cleared before and after a run."""
        ready = [c.ready_file for c in self.children if c.ready_file is not None]
        return [*ready, self.progress_file, self.progress_file.with_suffix(".tmp")]

    def write_run_json(self, **extra: object) -> None:
        """``run.json``: what was run (scenario, variant, overrides, recording id) and ``extra``
        (the outcome, once known), so that the run directory describes itself."""
        self.run_json.write_text(json.dumps({**self.described, **extra}, indent=2) + "\n")

    def _wait_ready(self, child: Child) -> None:
        if child.ready_file is None:
            return
        deadline = time.monotonic() + self.ready_timeout_s
        while not child.ready_file.exists():
            if child.returncode is not None:
                raise HilError(
                    f"{child.role} exited with status {child.returncode} before it was ready:\n"
                    f"{child.tail()}"
                )
            if time.monotonic() > deadline:
                raise HilError(
                    f"{child.role} not ready after {self.ready_timeout_s} s:\n{child.tail()}"
                )
            time.sleep(0.02)

    def _progress(self) -> tuple[int, int] | None:
        try:
            done, planned = self.progress_file.read_text().split()
            return int(done), int(planned)
        except (OSError, ValueError):
            return None

    def run(self) -> bool:
        """Run to the end or to the first failure; True when everything went well."""
        self.write_run_json()
        for f in self._flags():
            f.unlink(missing_ok=True)
        try:
            self.recorder.start()
            self._wait_ready(self.recorder)
            self.emulator.start()
            self._wait_ready(self.emulator)
            self.controller.start()
            self._watch()
        except HilError as err:
            self.failure = str(err)
        except KeyboardInterrupt:
            self.failure = "interrupted (Ctrl-C)"
        finally:
            self._shutdown()
            self.write_run_json(failure=self.failure, exit_codes=self.exit_codes)
        return self.failure is None

    def _watch(self) -> None:
        last_progress: tuple[int, int] | None = None
        last_change = time.monotonic()
        while True:
            rc = self.controller.returncode
            if rc is not None:
                if rc != 0:
                    self.failure = f"controller exited with status {rc}:\n{self.controller.tail()}"
                return
            for child in (self.emulator, self.recorder):
                if child.returncode is not None:
                    self.failure = (
                        f"{child.role} died (exit status {child.returncode}) during the run:\n"
                        f"{child.tail()}"
                    )
                    return
            p = self._progress()
            now = time.monotonic()
            if p is not None and p[0] >= p[1] and now - last_change > self.shutdown_s:
                self.failure = (
                    f"controller did not exit within {self.shutdown_s} s of its last cycle"
                )
                return
            if p != last_progress:
                last_progress, last_change = p, now
                if self.show_progress and p is not None:
                    _bar(*p)
            elif p is not None and 0 < p[0] < p[1] and now - last_change > self.hang_s + 2.0:
                self.failure = (
                    f"controller made no progress for {now - last_change:.1f} s "
                    f"(hung at cycle {p[0]})"
                )
                return
            time.sleep(0.05)

    def _shutdown(self) -> None:
        for child in (self.controller, self.emulator, self.recorder):
            code = child.stop()
            self.exit_codes[child.role] = code
        if self.show_progress:
            sys.stderr.write("\n")
        for f in self._flags():
            f.unlink(missing_ok=True)


def _bar(done: int, planned: int) -> None:
    width = 30
    frac = 0 if planned <= 0 else min(1.0, done / planned)
    n = int(frac * width)
    sys.stderr.write(
        f"\r[{'#' * n}{'.' * (width - n)}] {100 * frac:5.1f} %  {done}/{planned} cycles"
    )
    sys.stderr.flush()
