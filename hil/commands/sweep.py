"""``hil sweep SWEEP.toml [--scheduler ADDRESS] [--workers N] [--out DIR] [--resume]``.

Runs a grid (or random samples) of lockstep runs of one scenario variant, each point with some
of its keys set (the sweep file, :mod:`hil.core.sweep`), on Dask distributed: an embedded
``LocalCluster`` of ``--workers`` processes (default: one per CPU), or the running cluster whose
scheduler is at ``--scheduler tcp://HOST:8786``. Every point is first checked as ``hil check``
would (nothing starts while one is wrong), then runs as ``hil run --mode lockstep --poll-us 0``
without plots in its own directory, ``OUT/points/<point>/`` (:mod:`hil.processes.sweep_point`).
Results: ``sweep.parquet`` and ``sweep.csv`` (a row per point), ``sweep.md`` (the margins per
axis, plots, failed points) and ``sweep.json`` (the sweep, its points, the margins), in
``--out``. A point that fails or crashes is a row with its error; Ctrl-C cancels the points
still running (each run stops and writes its report), writes what is done, and leaves no
process behind. Exit status: 0 when the sweep ran and its nominal point passes every target,
3 when the nominal point fails, 2 for a bad sweep file or point, 130 when interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError
from hil.core.sweep import Point, Sweep, load_sweep, point_scenario
from hil.results.rundir import write_json_atomic

__all__ = ["register"]

#: the sweep's own record in --out: the sweep file's text, its points, the margins
SWEEP_JSON = "sweep.json"
POINTS_DIR = "points"
ROW_JSON = "row.json"
#: a point's wall-clock limit: this, plus this many seconds per simulated second
TIMEOUT_BASE_S = 120.0
TIMEOUT_PER_SIM_S = 30.0
#: how long a --scheduler's cluster may take to have a worker, s
WORKERS_TIMEOUT_S = 60.0


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=__doc__)
    p.add_argument("sweep", type=Path, help="the sweep file (TOML: scenario, [axes], ...)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="a running Dask scheduler (tcp://HOST:8786) whose workers run the points (they need "
        "this project installed, docs/sweep.md); default: an embedded LocalCluster",
    )
    p.add_argument(
        "--workers",
        type=int,
        help="processes of the embedded cluster, one point each at a time (default: one per CPU)",
    )
    p.add_argument("--out", type=Path, help="sweep directory (default: runs/sweep-<name>-<time>)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="--out holds this sweep, in part: run only the points without a row there",
    )
    p.add_argument(
        "--refine",
        metavar="AXIS",
        help="after the grid, bisect AXIS (a numeric axis's dotted key) between its last "
        "passing and first failing value, on each side of the nominal value",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        help="--refine: stop when the interval is at most this wide (the axis's unit)",
    )
    p.add_argument(
        "--refine-runs",
        type=int,
        default=8,
        help="--refine: at most this many bisection steps per side (default 8)",
    )
    p.add_argument(
        "--point-timeout",
        type=float,
        help=f"a point's wall-clock limit, s (default {TIMEOUT_BASE_S:g} + "
        f"{TIMEOUT_PER_SIM_S:g} per simulated second)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.results.sweep import margins, nominal_points, write_markdown, write_tables

    sweep = load_sweep(args.sweep)
    _check_args(args, sweep)
    points = sweep.points()
    out: Path = args.out or Path("runs") / f"sweep-{sweep.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    text = sweep.path.read_text(encoding="utf-8")
    fresh = not out.exists()
    rows = _prepare_out(out, sweep, text, points, resume=args.resume)
    # every point checked before anything starts (hil check's checks), each named
    try:
        docs, labels, durations = _check_points(sweep, points, out)
    except BaseException:
        if fresh:  # nothing ran: the directory made for it goes (the same --out works again)
            shutil.rmtree(out, ignore_errors=True)
        raise
    for name, row in list(rows.items()):
        if row.get("scenario_sha256") != _digest(docs[name]):
            del rows[name]
    todo = [p for p in points if p.name not in rows]
    say = _Progress(len(points), len(points) - len(todo), quiet=args.quiet)
    manifest: dict[str, Any] = {
        "sweep_file": str(sweep.path.resolve()),
        "sweep_text": text,
        "scenario": str(sweep.scenario.resolve()),
        "variant": sweep.variant,
        "axes": {a.key: list(a.values) for a in sweep.axes},
        "nominal": sweep.nominal,
        "seeds": list(sweep.seeds),
        "points": [{"name": p.name, "axes": dict(p.values), "seed": p.seed} for p in points],
    }
    write_json_atomic(out / SWEEP_JSON, manifest)
    interrupted = False
    refined_sides: set[str] = set()
    started = time.monotonic()
    engine = _Engine(args, out)
    try:
        engine.start()
    except BaseException:  # no scheduler, no worker, a Ctrl-C: nothing ran
        engine.close()
        if fresh:
            shutil.rmtree(out, ignore_errors=True)
        raise
    try:
        say.start(engine.describe())

        tasks_text: dict[str, str] = dict(docs)

        def task(p: Point, doc: str, duration: float) -> dict[str, Any]:
            tasks_text[p.name] = doc
            timeout = args.point_timeout or TIMEOUT_BASE_S + TIMEOUT_PER_SIM_S * duration
            return {
                "name": p.name,
                "dir": str((out / POINTS_DIR / p.name).resolve()),
                "scenario": doc,
                "timeout_s": timeout,
            }

        def take(p: Point, result: Mapping[str, Any]) -> dict[str, Any]:
            row = _row(p, result, labels, out, tasks_text[p.name])
            rows[p.name] = row
            say.done(p, row)
            return row

        for p, result in engine.map([(p, task(p, docs[p.name], durations[p.name])) for p in todo]):
            take(p, result)
        if args.refine:
            refine_points, refined_sides = _refine(
                sweep, rows, args, engine, task, take, start=len(points), out=out
            )
            manifest["refined"] = [
                {"name": p.name, "axes": dict(p.values), "seed": p.seed} for p in refine_points
            ]
    except KeyboardInterrupt:
        interrupted = True
        print("\nhil sweep: interrupted: cancelling the points still running", file=sys.stderr)
        try:
            engine.cancel()
        except KeyboardInterrupt:  # a second Ctrl-C: no more waiting, the outputs still go
            print("hil sweep: interrupted again: closing at once", file=sys.stderr)
    finally:
        try:
            engine.close()
        except KeyboardInterrupt:
            print("hil sweep: interrupted while closing", file=sys.stderr)
        say.end()
    ordered = sorted(rows.values(), key=lambda r: (r.get("refined", False), r["point"]))
    axes_keys = [a.key for a in sweep.axes]
    margin_list = [
        m for a in sweep.axes if a.numeric for m in margins(ordered, a.key, sweep.nominal)
    ]
    for m in margin_list:
        m.refined = m.axis == args.refine and m.side in refined_sides
    manifest["margins"] = [m.as_dict() for m in margin_list]
    manifest["interrupted"] = interrupted
    manifest["wall_s"] = time.monotonic() - started
    write_json_atomic(out / SWEEP_JSON, manifest)
    write_tables(out, ordered, axes_keys)
    header = [
        f"Sweep `{sweep.path}` of `{sweep.scenario}`"
        + (f", variant `{sweep.variant}`" if sweep.variant else "")
        + f": {len(points)} points"
        + (f" ({len(sweep.seeds)} seeds each)" if sweep.seeds else "")
        + f", on {engine.describe()}.",
        "",
        "| axis | values (the first: nominal) |",
        "| --- | --- |",
        *(f"| `{a.key}` | {', '.join(map(repr, a.values))} |" for a in sweep.axes),
        "",
    ]
    notes = []
    if interrupted:
        notes.append(
            f"**Interrupted**: {len([r for r in ordered if not r.get('refined')])} of "
            f"{len(points)} points ran; `hil sweep {sweep.path} --out {out} --resume` runs "
            "the rest."
        )
    write_markdown(
        out,
        title=f"Sweep {sweep.name}",
        header=header,
        rows=ordered,
        axes=sweep.axes,
        nominal=sweep.nominal,
        margin_list=margin_list,
        notes=notes,
    )
    nominal_rows = nominal_points(ordered, sweep.nominal)
    nominal_ok = bool(nominal_rows) and all(r.get("passed") for r in nominal_rows)
    print(f"hil sweep: {len(ordered)} runs in {out} (sweep.md, sweep.parquet, sweep.csv)")
    if nominal_rows and not nominal_ok:
        print("hil sweep: the nominal point fails: its margins are undefined")
    for m in margin_list:
        print(f"  margin {m.axis} ({m.side}): {m.describe()}")
    if interrupted:
        return 130
    return 0 if nominal_ok else 3


def _check_args(args: argparse.Namespace, sweep: Sweep) -> None:
    if args.scheduler and args.workers is not None:
        raise ConfigError(
            "--workers sizes the embedded cluster; with --scheduler the cluster's own workers "
            "run the points"
        )
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise ConfigError(f"--workers (={args.workers}) must be in [1, 256]")
    if args.point_timeout is not None and not args.point_timeout > 0:
        raise ConfigError(f"--point-timeout (={args.point_timeout}) must be > 0 s")
    if args.refine is None:
        if args.tolerance is not None:
            raise ConfigError("--tolerance goes with --refine AXIS")
        return
    axis = sweep.axis(args.refine)
    if not axis.numeric:
        raise ConfigError(f"--refine {args.refine}: the axis is not numeric")
    if args.tolerance is None or not args.tolerance > 0:
        raise ConfigError(f"--refine {args.refine}: needs --tolerance X > 0 (the axis's unit)")
    if not 1 <= args.refine_runs <= 64:
        raise ConfigError(f"--refine-runs (={args.refine_runs}) must be in [1, 64]")


def _prepare_out(
    out: Path, sweep: Sweep, text: str, points: list[Point], *, resume: bool
) -> dict[str, dict[str, Any]]:
    """Create ``out``; with ``resume``, the rows already there (by point name). An ``out``
    that is not empty is refused without ``resume``; with it, one of another sweep is."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is not a directory")
    rows: dict[str, dict[str, Any]] = {}
    if out.is_dir() and any(out.iterdir()):
        if not resume:
            raise ConfigError(
                f"--out {out}: not empty; give --resume to go on with the sweep there, or "
                "another --out"
            )
        try:
            before = json.loads((out / SWEEP_JSON).read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise ConfigError(
                f"--out {out}: --resume: no {SWEEP_JSON} of a sweep there ({err})"
            ) from err
        if before.get("sweep_text") != text:
            raise ConfigError(
                f"--out {out}: --resume: the sweep there was made by another text of "
                f"{sweep.path} (its points would differ); use another --out"
            )
        by_name = {p.name: p for p in points}
        for f in sorted((out / POINTS_DIR).glob(f"*/{ROW_JSON}")):
            try:
                row = json.loads(f.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue  # a row cut short (a kill while writing): the point runs again
            p = by_name.get(f.parent.name)
            if p is not None and p.same({"axes": _axes_of(row), "seed": row.get("seed")}):
                rows[p.name] = row
        # a row of a point whose scenario has changed since (the scenario file edited) is not
        # this sweep's: it runs again (checked once the points' scenarios are made, run())
    elif resume:
        raise ConfigError(f"--out {out}: --resume: nothing to resume there")
    out.mkdir(parents=True, exist_ok=True)
    return rows


def _axes_of(row: Mapping[str, Any]) -> dict[str, Any]:
    return {k[5:]: v for k, v in row.items() if k.startswith("axis.")}


def _check_points(
    sweep: Sweep, points: list[Point], out: Path
) -> tuple[dict[str, str], list[str], dict[str, float]]:
    """Every point's scenario file written and checked (``hil check``: keys, models, the bus
    schedule, the faults for lockstep); the points' TOML texts, the variant's label names and
    each point's duration (s).

    Raises
    ------
    ConfigError
        Naming every point that fails, with its values and problems.
    """
    import tomli_w

    from hil.commands.check import check_scenario
    from hil.core.config import load_scenario

    docs: dict[str, str] = {}
    durations: dict[str, float] = {}
    labels: list[str] = []
    problems: list[str] = []
    cache: dict[str, list[str]] = {}  # the same document is checked once
    for p in points:
        values = ", ".join(f"{k}={v!r}" for k, v in p.values.items())
        try:
            doc = point_scenario(sweep, p)
        except ConfigError as err:
            problems.append(f"point {p.name} ({values}): {err}")
            continue
        text = tomli_w.dumps(doc)
        docs[p.name] = text
        d = out / POINTS_DIR / p.name
        d.mkdir(parents=True, exist_ok=True)
        path = d / "scenario.toml"
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
        digest = _digest(text)
        if digest not in cache:
            cache[digest] = check_scenario(path, mode="lockstep").problems
        if cache[digest]:
            problems += [
                f"point {p.name} ({values}): {q.replace(str(path), 'its scenario')}"
                for q in dict.fromkeys(cache[digest])
            ]
            continue
        variant = load_scenario(path).variants[0]
        durations[p.name] = variant.control.duration_s
        labels = list(variant.labels)
    if problems:
        shown = problems[:20]
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        raise ConfigError(
            f"{sweep.path}: {len(problems)} problem(s) in its points, nothing ran:\n  "
            + "\n  ".join(shown)
            + more
        )
    return docs, labels, durations


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _row(
    p: Point, result: Mapping[str, Any], labels: list[str], out: Path, scenario: str
) -> dict[str, Any]:
    """The point's row, written to ``points/<name>/row.json`` (and the report, where its run
    directory is on another machine); ``scenario_sha256`` is its scenario text's, for
    ``--resume``."""
    from hil.results.sweep import row_of

    row = row_of(p.values, p.seed, p.name, result, labels=labels, refined=p.refined)
    row["scenario_sha256"] = _digest(scenario)
    d = out / POINTS_DIR / p.name
    d.mkdir(parents=True, exist_ok=True)
    report = result.get("report")
    if report is not None and not (Path(str(result.get("run_dir"))) / "report.json").exists():
        write_json_atomic(d / "report.json", report)
    if not result.get("cancelled"):  # a cancelled point is not done: --resume runs it again
        write_json_atomic(d / ROW_JSON, row)
    return row


def _refine(
    sweep: Sweep,
    rows: dict[str, dict[str, Any]],
    args: argparse.Namespace,
    engine: _Engine,
    task: Callable[[Point, str, float], dict[str, Any]],
    take: Callable[[Point, Mapping[str, Any]], dict[str, Any]],
    *,
    start: int,
    out: Path,
) -> tuple[list[Point], set[str]]:
    """Bisection of ``--refine``'s axis on each side of the nominal value with a boundary
    (last passing a, first failing b): the midpoint runs (every seed), and replaces a or b by
    whether it passed, until ``|b - a| <= --tolerance`` or ``--refine-runs`` steps. Returns
    the points run and the sides (``up``, ``down``) where a midpoint ran."""
    import tomli_w

    from hil.core.config import load_scenario
    from hil.results.sweep import margins

    axis = sweep.axis(args.refine)
    made: list[Point] = []
    sides_run: set[str] = set()
    index = 0
    sides = [
        m for m in margins(list(rows.values()), axis.key, sweep.nominal) if m.first_fail is not None
    ]
    bounds = {m.side: [m.last_pass, m.first_fail] for m in sides}
    for _ in range(args.refine_runs):
        batch: list[tuple[Point, dict[str, Any]]] = []
        for side, (a, b) in bounds.items():
            if abs(b - a) <= args.tolerance:
                continue
            mid = (a + b) / 2
            if axis.integer:
                mid = math.floor(mid) if side == "up" else math.ceil(mid)
                if mid in (a, b):
                    continue
            values = {**sweep.nominal, axis.key: mid}
            for seed in sweep.seeds or (None,):
                p = Point(start + index, values, seed, refined=True)
                index += 1
                doc = tomli_w.dumps(point_scenario(sweep, p))
                d = out / POINTS_DIR / p.name
                d.mkdir(parents=True, exist_ok=True)
                (d / "scenario.toml").write_text(doc, encoding="utf-8")
                duration = load_scenario(d / "scenario.toml").variants[0].control.duration_s
                batch.append((p, task(p, doc, duration)))
                made.append(p)
                sides_run.add(side)
        if not batch:
            break
        passed: dict[Any, bool] = {}
        for p, result in engine.map(batch):
            row = take(p, result)
            v = p.values[axis.key]
            passed[v] = passed.get(v, True) and bool(row.get("passed"))
        for ab in bounds.values():
            mid_values = [v for v in passed if min(ab) < v < max(ab)]
            for v in mid_values:
                ab[0 if passed[v] else 1] = v
    return made, sides_run


class _Engine:
    """Dask distributed: the embedded LocalCluster or a running scheduler's cluster."""

    def __init__(self, args: argparse.Namespace, out: Path) -> None:
        self.args = args
        self.out = out
        self.client: Any = None
        self.cluster: Any = None
        self.event: Any = None
        self.futures: list[Any] = []
        self.event_name = f"hil-sweep-cancel-{os.getpid()}-{time.time_ns()}"
        self.workers = 0

    def start(self) -> None:
        import logging

        import dask
        from distributed import Client, Event, LocalCluster

        if self.args.scheduler:
            try:
                self.client = Client(self.args.scheduler, timeout="20s")
            except OSError as err:
                raise ConfigError(
                    f"--scheduler {self.args.scheduler}: no Dask scheduler answers there ({err})"
                ) from err
        else:
            n = self.args.workers or os.cpu_count() or 1
            # the workers ignore SIGINT (inherited, and Python leaves an ignored SIGINT alone):
            # a Ctrl-C at the terminal is the sweep's to handle, by cancelling the points
            before = signal.signal(signal.SIGINT, signal.SIG_IGN)
            # a point whose worker died is a row with its error, not a second run in the same
            # directory beside the first one's remains (Dask retries it 3 times by default)
            dask.config.set({"distributed.scheduler.allowed-failures": 0})
            try:
                self.cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                    host="127.0.0.1",
                )
            finally:
                signal.signal(signal.SIGINT, before)
            self.client = Client(self.cluster)
        try:  # a cluster without workers would hold the points for ever
            self.client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
        except TimeoutError as err:
            where = self.args.scheduler or "the embedded cluster"
            raise ConfigError(
                f"--scheduler {where}: no Dask worker joined the scheduler in "
                f"{WORKERS_TIMEOUT_S:g} s (start one: dask worker ADDRESS)"
            ) from err
        self.workers = len(self.client.scheduler_info().get("workers", {}))
        self.event = Event(self.event_name, client=self.client)

    def describe(self) -> str:
        if self.args.scheduler:
            return f"the Dask cluster at {self.args.scheduler} ({self.workers} workers)"
        return f"an embedded Dask LocalCluster of {self.workers} workers"

    def map(
        self, tasks: list[tuple[Point, dict[str, Any]]]
    ) -> Iterable[tuple[Point, dict[str, Any]]]:
        """Submit every task; yield ``(point, result)`` as they finish. A task that raises
        (its worker died: ``KilledWorker``) yields a result with its error."""
        from distributed import as_completed

        from hil.processes.sweep_point import run_point

        by_future = {}
        for p, t in tasks:
            fut = self.client.submit(
                run_point, t, self.event_name, key=f"{p.name}-{self.event_name}", pure=False
            )
            by_future[fut] = (p, t)
            self.futures.append(fut)
        for fut in as_completed(list(by_future)):
            p, t = by_future[fut]
            try:
                result = fut.result()
            except Exception as err:  # the worker died under the point, or the task broke
                result = {
                    "name": p.name,
                    "report": None,
                    "exit_status": None,
                    "error": f"the task failed: {type(err).__name__}: {err}",
                    "run_dir": str(Path(t["dir"]) / "run"),
                }
            yield p, result

    def cancel(self) -> None:
        """Set the cancel event (each running point stops its run, which writes its report),
        then wait for the running points to return (at most a minute)."""
        if self.event is None:
            return
        try:
            self.event.set()
            from distributed import wait

            pending = [f for f in self.futures if not f.done()]
            if pending:
                wait(pending, timeout=60)
        except Exception as err:  # the scheduler is gone: nothing to wait for
            print(f"hil sweep: cancelling: {type(err).__name__}: {err}", file=sys.stderr)

    def close(self) -> None:
        """The client, then the embedded cluster; any process of ours still alive after is
        stopped (SIGTERM, then SIGKILL): no worker and no run is left behind."""
        import psutil  # type: ignore[import-untyped,unused-ignore]

        me = psutil.Process()
        # multiprocessing's resource tracker is not a worker: it ends when this process does
        before = [p for p in me.children(recursive=True) if not _resource_tracker(p)]
        for closing in (self.client, self.cluster):
            if closing is None:
                continue
            try:
                closing.close(timeout=30) if closing is self.client else closing.close()
            except Exception as err:
                print(f"hil sweep: closing Dask: {type(err).__name__}: {err}", file=sys.stderr)
        alive = [p for p in before if p.is_running()]
        _, alive = psutil.wait_procs(alive, timeout=10)
        for p in alive:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.terminate()
        _, alive = psutil.wait_procs(alive, timeout=10)
        for p in alive:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.kill()


def _resource_tracker(p: Any) -> bool:
    import psutil  # type: ignore[import-untyped,unused-ignore]

    try:
        return "multiprocessing.resource_tracker" in " ".join(p.cmdline())
    except psutil.Error:
        return False


class _Progress:
    """One line on stderr: points done (failed), elapsed, time left (by the mean so far)."""

    def __init__(self, total: int, done: int, *, quiet: bool) -> None:
        self.total = total
        self.done_before = done
        self.count = done
        self.failed = 0
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self.t0 = time.monotonic()

    def start(self, where: str) -> None:
        if not self.quiet:
            skipped = f", {self.done_before} done before (--resume)" if self.done_before else ""
            print(f"hil sweep: {self.total} points{skipped}, on {where}", file=sys.stderr)

    def done(self, p: Point, row: Mapping[str, Any]) -> None:
        if not p.refined:
            self.count += 1
        self.failed += 0 if row.get("passed") else 1
        if self.quiet:
            return
        elapsed = time.monotonic() - self.t0
        ran = self.count - self.done_before
        left = (self.total - self.count) * elapsed / ran if ran else float("nan")
        what = f"{p.name} {'passed' if row.get('passed') else 'FAILED'}"
        if row.get("error"):
            what += f" ({row['error']})"
        line = (
            f"hil sweep: {self.count}/{self.total} points, {self.failed} failed, "
            f"{_clock(elapsed)} elapsed, ~{_clock(left)} left: {what}"
        )
        if self.tty:
            print(f"\r\033[K{line[:200]}", end="", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)

    def end(self) -> None:
        if self.tty and not self.quiet:
            print(file=sys.stderr)


def _clock(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    m, sec = divmod(int(s), 60)
    return f"{m // 60}:{m % 60:02d}:{sec:02d}" if m >= 60 else f"{m:02d}:{sec:02d}"
