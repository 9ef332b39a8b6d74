"""One point of a sweep: a ``hil run`` in lockstep, as a task of a Dask worker (``hil sweep``).

:func:`run_point` is what ``hil sweep`` submits: it takes the point's scenario as text (so the
worker needs no file of the client's), writes it into the point's directory, runs
``hil run POINT/scenario.toml --mode lockstep --poll-us 0 --no-offline --no-recording
--no-reference --plots none`` there as its own OS process on a fresh loopback channel, and returns
the run's report (its content: nothing depends on a shared file system) with what went wrong,
if anything. It never raises for a run that fails, crashes or hangs: that is a row with its
error.

The ``hil run`` process joins the worker as its supervisor (``HIL_SUPERVISOR_PID``,
:func:`hil.processes.supervisor.join_supervisor`): a worker that dies, however it dies, takes the
run down with it (SIGTERM: the run stops and still writes its report), and the run's own three
processes die with the run. The process is in a session of its own, so a Ctrl-C at the terminal
reaches the sweep, which cancels its points (a ``distributed.Event`` each task polls), not every
run at once.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from hil.processes.supervisor import SUPERVISOR_ENV

__all__ = ["POINT_LOG", "RUN_DIR", "SCENARIO_FILE", "run_point"]

#: in a point's directory: its scenario, the ``hil run`` output, the run directory
SCENARIO_FILE = "scenario.toml"
POINT_LOG = "hil_run.log"
RUN_DIR = "run"
#: how often the task looks at its run (and at the sweep's cancel event), s
POLL_S = 0.25
#: after SIGTERM (cancel, timeout), how long the run has to write its report before SIGKILL, s
TERM_GRACE_S = 30.0


def run_point(task: Mapping[str, Any], cancel_event: str | None = None) -> dict[str, Any]:
    """Run one point; returns ``{name, report, exit_status, error, cancelled, run_dir, host,
    wall_s, log_tail}``.

    Parameters
    ----------
    task : mapping
        ``name`` (the point's directory name), ``dir`` (the point's directory: made on the
        worker), ``scenario`` (the point's scenario file, as TOML text), ``timeout_s`` (the run's
        wall-clock limit), optional ``hil_args`` (more ``hil run`` arguments).
    cancel_event : str, optional
        The name of a :class:`distributed.Event`: when it is set the run is stopped (SIGTERM) and
        the result says ``cancelled``. None: no cancelling (outside Dask).
    """
    started = time.monotonic()
    point_dir = Path(task["dir"])
    point_dir.mkdir(parents=True, exist_ok=True)
    scenario = point_dir / SCENARIO_FILE
    if not scenario.exists() or scenario.read_text(encoding="utf-8") != task["scenario"]:
        scenario.write_text(task["scenario"], encoding="utf-8")
    run_dir = point_dir / RUN_DIR
    argv = [
        sys.executable,
        "-m",
        "hil",
        "run",
        str(scenario),
        *("--mode", "lockstep", "--poll-us", "0", "--bus", "loopback:sweep"),
        *("--out", str(run_dir), "--overwrite"),
        *("--no-offline", "--no-recording", "--no-reference", "--plots", "none", "--quiet"),
        *task.get("hil_args", ()),
    ]
    env = {**os.environ, SUPERVISOR_ENV: str(os.getpid())}
    cancelled = _cancel_check(cancel_event)
    if cancelled():  # queued when the sweep was interrupted: the run never starts
        return {
            "name": task["name"],
            "report": None,
            "exit_status": None,
            "error": "cancelled before it started (the sweep was interrupted)",
            "cancelled": True,
            "run_dir": str(run_dir),
            "host": socket.gethostname(),
            "wall_s": time.monotonic() - started,
            "log_tail": "",
        }
    # an earlier attempt's report (a cancelled point, --resume) must not pass for this run's:
    # hil run --overwrite clears the directory only once it has read the scenario
    (run_dir / "report.json").unlink(missing_ok=True)
    timeout_s = float(task["timeout_s"])
    error = None
    was_cancelled = False
    with (point_dir / POINT_LOG).open("wb") as log:
        proc = subprocess.Popen(
            argv, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        try:
            while proc.poll() is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(POLL_S)
                if proc.returncode is not None:
                    break
                if cancelled():
                    was_cancelled = True
                    error = "cancelled (the sweep was interrupted)"
                    _stop(proc)
                elif time.monotonic() - started > timeout_s:
                    error = f"timed out: the run took over {timeout_s:g} s (stopped)"
                    _stop(proc)
        finally:
            if proc.poll() is None:  # the task itself is going (an exception): no run left
                _stop(proc)
    rc = proc.returncode
    report = _read_json(run_dir / "report.json")
    tail = _tail(point_dir / POINT_LOG)
    if error is None:
        if rc < 0:
            error = f"hil run was killed by {signal.Signals(-rc).name}"
        elif rc == 2:
            last = (tail.strip().splitlines() or ["(no output)"])[-1]
            error = f"hil run refused the point (exit 2): {last}"
        elif rc not in (0, 1, 3):
            error = f"hil run exited with status {rc}"
        elif report is None:
            error = f"hil run exited with status {rc} and wrote no report.json"
        elif report.get("outcome") != "ok":
            error = _one_line(report.get("error") or "the run failed (report.json: outcome failed)")
    return {
        "name": task["name"],
        "report": report,
        "exit_status": rc,
        "error": error,
        "cancelled": was_cancelled,
        "run_dir": str(run_dir),
        "host": socket.gethostname(),
        "wall_s": time.monotonic() - started,
        "log_tail": tail,
    }


def _one_line(error: str) -> str:
    """A run's error for a row: its first line, with the process's last ERROR line where the
    error quotes a log's tail (``controller exited with status 1:`` and warnings, tracebacks);
    the whole text stays in the point's report.json."""
    lines = [ln.strip() for ln in error.splitlines() if ln.strip()]
    if len(lines) <= 1:
        return error.strip()
    said = [ln for ln in lines[1:] if " ERROR " in f" {ln} " or ln.startswith("ERROR")]
    return f"{lines[0].rstrip(':')}: {(said or lines[-1:])[-1]}"


def _cancel_check(name: str | None) -> Callable[[], bool]:
    if name is None:
        return lambda: False
    from distributed import Event

    event = Event(name)

    def check() -> bool:
        try:
            return bool(event.is_set())
        except Exception:  # the scheduler is gone: nobody waits for this run any more
            return True

    return check


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM (the run stops and writes its report), then SIGKILL to its whole session."""
    try:
        proc.terminate()
        proc.wait(TERM_GRACE_S)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    except ProcessLookupError:
        pass


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _tail(path: Path, n: int = 4000) -> str:
    try:
        data = path.read_bytes()
    except OSError:
        return ""
    return data[-n:].decode("utf-8", "replace")
