"""The report's plots (matplotlib, PNG through Agg), drawn from a run's arrays alone.

Figures are made with :class:`matplotlib.figure.Figure` directly, not ``pyplot``: no global
state, no display, no backend to select.

``run_plots`` draws what a reader of one run asks for:

* ``step_response.png``: each stepped joint against its reference, with the targets of the
  scenario's ``[spec]`` drawn (the ±band settling band, the overshoot limit, the rise-time and
  settling-time limits), the measured figures written beside (as paper 000's Fig. 9);
* ``angles.png``, ``velocities.png``, ``torques.png`` (and ``currents.png``): every coordinate
  over time (as paper 001's Figs. 2–7), the truth beside what the controller measured;
* ``velocity_estimate.png``: the Kalman and finite-difference estimates against the true velocity;
* ``timing.png``: histograms (overflow counted) and per-cycle time series of SYNC lateness (with
  the machine's bare-loop baseline), TPDO latency, compute time and RPDO latency (bus runs; the
  compute time only offline);
* ``bus_load.png``: the modelled bus load of each SYNC cycle, with the spec's limits;
* ``mechanism.png``: the mechanism at a few instants, with the tool tip's path (and the
  reference path);

with the offline run drawn beside the bus run wherever both exist (dashed). ``variants_plot``
sets the step responses of all variants of an offline run side by side.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, NullLocator

from hil.core.config import Variant
from hil.results.drawing import drawing, tip
from hil.results.figures import nis_figures, rms
from hil.results.references import LawReference, StepLevels
from hil.results.summary import format_value
from plant_emulator.mechanisms.base import FloatArray, Mechanism
from plant_emulator.plant import CoupledPlant

__all__ = ["Plot", "RunData", "markdown", "rendering", "run_plots", "save_figure", "variants_plot"]

DPI = 100
WIDTH_IN = 9.0
_BUS = "tab:blue"
_OFFLINE = "tab:purple"
_TRUE = "0.45"
_REF = "black"
_KF = "tab:green"
_FD = "tab:orange"
_LIMIT = "tab:red"


@dataclass(frozen=True)
class Plot:
    """One PNG: ``name`` (file stem), ``path``, ``caption`` (one line for the report)."""

    name: str
    path: Path
    caption: str


@dataclass
class RunData:
    """The arrays of one run that the plots draw (SI units; NaN where a value is unknown).

    ``trace`` is a :class:`~hil.processes.offline.Trace`; ``tau_true`` the joint torque each drive
    applied (N·m, shape (m, n_act)), from the emulator's truth; ``timing`` the controller's
    per-cycle figures (µs); ``baseline_us`` the bare loop's SYNC lateness (µs);
    ``bus_load_pct`` the modelled load of each SYNC cycle (%).
    """

    label: str
    trace: Any
    tau_true: FloatArray | None = None
    timing: Mapping[str, FloatArray] = field(default_factory=dict)
    baseline_us: FloatArray | None = None
    bus_load_pct: FloatArray | None = None
    metrics: Sequence[Mapping[str, Any]] = ()
    realtime: bool = False


# -- helpers ---------------------------------------------------------------------------------------
def _figure(
    rows: int,
    cols: int = 1,
    height: float = 2.3,
    *,
    width: float = WIDTH_IN,
    right_in: float = 0.25,
    sharex: bool = True,
    gap_in: float = 0.45,
    col_gap_in: float = 0.75,
    top_in: float = 0.75,
) -> tuple[Figure, list[Axes]]:
    """A figure of ``rows`` x ``cols`` axes of ``height`` inches each, margins in inches.

    The margins are set by hand: a layout engine (constrained, tight) doubles the drawing time
    of these figures, and their layouts are regular enough not to need one.
    """
    bottom_in, left_in = 0.55, 0.85
    fig_h = top_in + bottom_in + height * rows + gap_in * (rows - 1)
    fig = Figure(figsize=(width, fig_h))
    axes = fig.subplots(rows, cols, sharex=sharex, squeeze=False)
    ax_w = (width - left_in - right_in - col_gap_in * (cols - 1)) / cols
    fig.subplots_adjust(
        left=left_in / width,
        right=1 - right_in / width,
        top=1 - top_in / fig_h,
        bottom=bottom_in / fig_h,
        hspace=gap_in / height,
        wspace=col_gap_in / ax_w,
    )
    return fig, list(axes.ravel())


def _grid(n: int) -> tuple[int, int]:
    return (n, 1) if n <= 3 else ((n + 1) // 2, 2)


_P = ParamSpec("_P")
_T = TypeVar("_T")

#: a line of more points than this is drawn as each bucket's extremes (:func:`_thin`)
MAX_LINE_POINTS = 20_000


def _thin(t: Any, y: Any) -> tuple[Any, Any]:
    """``(t, y)`` of a line, thinned to at most :data:`MAX_LINE_POINTS` points where longer: the
    samples in :data:`MAX_LINE_POINTS` / 2 buckets of equal length, each kept as its lowest and
    its highest sample, in time order (every spike stays; NaN gaps stay gaps). A 600 s run at
    1 kHz has 600,000 points a line, some 400 times what a plot's width in pixels can show:
    drawn whole, a run's plots took 1 GiB and more and minutes of Agg."""
    t, y = np.asarray(t), np.asarray(y)
    n = len(y)
    if n <= MAX_LINE_POINTS or y.ndim != 1 or len(t) != n:
        return t, y
    buckets = MAX_LINE_POINTS // 2
    k = -(-n // buckets)
    padded = np.full(buckets * k, np.nan)
    padded[:n] = y
    rows = padded.reshape(buckets, k)
    base = np.arange(buckets) * k
    lo = base + np.argmin(np.where(np.isnan(rows), np.inf, rows), axis=1)
    hi = base + np.argmax(np.where(np.isnan(rows), -np.inf, rows), axis=1)
    idx = np.unique(np.stack([lo, hi], axis=1))  # sorted, a bucket's one extreme once
    idx = idx[idx < n]
    return t[idx], y[idx]


#: what is left to do of a figure, and its axes (what its drawing costs, :func:`_shares`): the
#: saving of one drawn (:func:`save_figure`), or the drawing and saving (:func:`draw_later`)
_Job = tuple[Callable[[], object], int]
#: what :func:`rendering` saves (and draws) at its end, together, in parallel
_PENDING: list[list[_Job]] = []


def _save(fig: Figure, path: Path, title: str) -> None:
    """``title``: the plot's caption, then (on a second line) the run. Inside
    :func:`rendering` the figure is saved when that ends."""
    fig.suptitle(title, fontsize=10.5)
    save_figure(fig, path)


def save_figure(fig: Figure, path: Path, dpi: int = DPI) -> None:
    """``fig.savefig(path, dpi=dpi)``, now or, inside :func:`rendering`, when that ends (with
    the other figures drawn inside it, in parallel)."""
    if _PENDING:
        _PENDING[-1].append((functools.partial(fig.savefig, path, dpi=dpi), len(fig.axes)))
        return
    fig.savefig(path, dpi=dpi)


def draw_later(axes: int, draw: Callable[..., object], *args: Any, **kwargs: Any) -> None:
    """``draw(*args, **kwargs)`` (a plot function: it draws a figure of about ``axes`` axes and
    saves it), now or, inside :func:`rendering`, when that ends: then the drawing itself is
    shared out among the processes too, not only the saving (building a figure's artists was
    0.4 s of the seven plots of a gymnast run, serial, before the saving in parallel)."""
    if _PENDING:
        _PENDING[-1].append((functools.partial(draw, *args, **kwargs), axes))
        return
    draw(*args, **kwargs)


def _do(jobs: list[_Job]) -> None:
    """Each job, here and now."""
    held = _PENDING[:]  # a drawing's save_figure saves at once, not into an outer rendering
    _PENDING.clear()
    try:
        for do, _ in jobs:
            do()
    finally:
        _PENDING[:] = held


@contextlib.contextmanager
def rendering(workers: int | None = None) -> Iterator[None]:
    """Save the figures :func:`save_figure` gets inside it at its end, and draw those
    :func:`draw_later` gets, shared out among ``workers`` processes (default: the CPUs this
    process may run on, at most 2).

    Drawing a figure (its artists, then ``savefig``: ticks, text, lines rasterised by Agg) is
    most of a plot's time and holds the GIL, so threads would not help: the figures are shared
    out between this process and forked children, each drawing and saving its share (the
    heaviest first, by axes). A child that fails leaves its share to this process, which does it
    again (its error, if any, is then raised here): no plot is lost to a child. Without
    ``os.fork`` (or one CPU), everything is done here one after the other."""
    _PENDING.append([])
    try:
        yield
    finally:
        jobs = _PENDING.pop()
    if workers is None:
        workers = min(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    shares = _shares(jobs, workers if hasattr(os, "fork") else 1)
    children: list[tuple[int, list[_Job]]] = []
    for share in shares[1:]:
        with warnings.catch_warnings():  # 3.12+ warns of fork beside threads (rerun's): the
            warnings.simplefilter("ignore", DeprecationWarning)  # child only draws, then exits
            pid = os.fork()
        if pid == 0:  # pragma: no cover - the child's exit status is what the parent sees
            status = 1
            try:
                _do(share)
                status = 0
            finally:
                os._exit(status)
        children.append((pid, share))
    _do(shares[0] if shares else [])
    deadline = time.monotonic() + _CHILD_TIMEOUT_S
    for pid, share in children:
        if not _child_done(pid, deadline):
            _do(share)


#: how long the figures' children may take, all together (s): then they are killed and their
#: share saved by the parent (a child stuck on a lock some other thread held at the fork)
_CHILD_TIMEOUT_S = 300.0


def _child_done(pid: int, deadline: float) -> bool:
    """Whether child ``pid`` exited 0 (waited for until ``deadline``, then killed)."""
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status) == 0
        if time.monotonic() > deadline:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return False
        time.sleep(0.005)


def _rendered(func: Callable[_P, _T]) -> Callable[_P, _T]:
    """``func`` inside :func:`rendering`: the figures it draws saved at its end, in parallel."""

    @functools.wraps(func)
    def rendered(*args: _P.args, **kwargs: _P.kwargs) -> _T:
        with rendering():
            return func(*args, **kwargs)

    return rendered


def _shares(jobs: list[_Job], n: int) -> list[list[_Job]]:
    """``jobs`` in ``n`` shares of about equal drawing time (its axes: ticks and their labels
    are most of it), the largest first, each to the share with the least so far."""
    n = max(1, min(n, len(jobs)))
    shares: list[list[_Job]] = [[] for _ in range(n)]
    load = [0] * n
    for job in sorted(jobs, key=lambda j: -j[1]):
        i = load.index(min(load))
        shares[i].append(job)
        load[i] += job[1]
    return [s for s in shares if s]


def _finite(v: FloatArray | None) -> bool:
    return v is not None and np.size(v) > 0 and bool(np.isfinite(v).any())


def _legend(ax: Axes, **kw: Any) -> None:
    """A small legend, "upper right" unless told (``best`` costs seconds on long runs)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc=kw.pop("loc", "upper right"), framealpha=0.85, **kw)


#: fault windows to shade on a time axis: (start s, end s or None: to the end, kind)
Windows = Sequence[tuple[float, float | None, str]]
_FAULT = "tab:purple"


def _shade(axes: Sequence[Axes], windows: Windows, *, scale: float = 1.0) -> None:
    """Shade each fault window on every axis of ``axes`` (x in s, or in cycles with ``scale``
    = 1 / period), the window's kind written once at its top, on the first axis."""
    for i, ax in enumerate(axes):
        if not ax.get_visible():
            continue
        lo, hi = ax.get_xlim()
        for start, end, kind in windows:
            a, b = start * scale, (hi if end is None else end * scale)
            ax.axvspan(a, b, color=_FAULT, alpha=0.12, lw=0)
            if i == 0:
                ax.text(
                    a,
                    1.0,
                    f" {kind}",
                    transform=ax.get_xaxis_transform(),
                    fontsize=7,
                    color=_FAULT,
                    va="top",
                    ha="left",
                    clip_on=True,
                )
        ax.set_xlim(lo, hi)


def _us(v: float) -> str:
    return f"{v:.0f} µs" if abs(v) >= 100 else f"{v:.3g} µs"


# -- the plots -------------------------------------------------------------------------------------
def step_response_plot(
    path: Path,
    title: str,
    joint_names: Sequence[str],
    levels: Sequence[StepLevels],
    runs: Sequence[tuple[str, Any, str, FloatArray, FloatArray]],
    spec: Mapping[str, float],
    band: float,
    metrics: Sequence[Mapping[str, Any]] = (),
    *,
    windows: Windows = (),
) -> None:
    """Each stepped joint against its targets.

    ``runs``: (label, colour, line style, t (s), measured q (m, n) rad) per run drawn;
    ``windows``: the fault plan's windows, shaded.
    """
    fig, axes = _figure(*_grid(len(levels)), height=2.8, right_in=2.55)
    t_end = max(float(r[3][-1]) for r in runs if len(r[3]))
    for ax, lv in zip(axes, levels, strict=False):
        name = joint_names[lv.joint]
        r0, r, step = lv.initial, lv.final, lv.final - lv.initial
        ax.axhline(r, color=_REF, lw=1.0, ls="--", label=f"reference {r:.4g} rad")
        ax.fill_between(
            [0.0, t_end],
            r - band * abs(step),
            r + band * abs(step),
            color="tab:green",
            alpha=0.18,
            lw=0,
            label=f"±{band * 100:g} % band",
        )
        overshoot_lim = None
        if "overshoot_pct_max" in spec:
            overshoot_lim = r + step * spec["overshoot_pct_max"] / 100.0
            ax.axhline(
                overshoot_lim,
                color=_LIMIT,
                lw=1.0,
                ls=":",
                label=f"overshoot limit {spec['overshoot_pct_max']:g} %",
            )
        for key, what, line_colour in (
            ("rise_time_s_max", "rise-time", _LIMIT),
            ("settling_time_s_max", "settling", "tab:brown"),
        ):
            if key in spec:
                ax.axvline(
                    spec[key],
                    color=line_colour,
                    lw=1.0,
                    ls="-.",
                    label=f"{what} limit {spec[key]:g} s",
                )
        for label, colour, ls, t, q in runs:
            ax.plot(*_thin(t, q[:, lv.joint]), color=colour, ls=ls, lw=1.4, label=label)
        rec = next((m for m in metrics if m.get("joint") == name), None)
        if rec is not None and rec.get("rise_time_s") is not None:
            ax.plot(rec["rise_time_s"], r, "v", color="black", ms=6, label="measured rise time")
        if rec is not None and rec.get("overshoot_pct") and len(runs):
            _, _, _, t0, q0 = runs[0]
            k = int(np.nanargmax((q0[:, lv.joint] - r0) / step))
            ax.plot(t0[k], q0[k, lv.joint], "^", color="black", ms=6, label="measured peak")
        if rec is not None:
            text = (
                f"{runs[0][0].rsplit(':', 1)[0]}:\n"
                f"overshoot {format_value(rec.get('overshoot_pct'), ' %')}\n"
                f"rise time {format_value(rec.get('rise_time_s'), ' s')}\n"
                f"settling {format_value(rec.get('settling_time_s'), ' s')}\n"
                f"steady-state error {format_value(rec.get('steady_state_error_pct'), ' %')}"
            )
            ax.text(
                0.98,
                0.05,
                text,
                transform=ax.transAxes,
                ha="right",
                va="bottom",
                fontsize=8,
                bbox={"boxstyle": "round", "fc": "white", "ec": "0.7", "alpha": 0.9},
            )
        seen = [r0, r + band * abs(step), r - band * abs(step)]
        if overshoot_lim is not None:
            seen.append(overshoot_lim)
        for *_, q in runs:
            seen += [float(np.nanmin(q[:, lv.joint])), float(np.nanmax(q[:, lv.joint]))]
        lo, hi = min(seen), max(seen)
        ax.set_ylim(lo - 0.06 * (hi - lo), hi + 0.06 * (hi - lo))
        ax.set_xlim(0.0, t_end)
        ax.set_ylabel(f"{name} (rad)")
        ax.grid(alpha=0.3)
        _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    for ax in axes[len(levels) :]:
        ax.set_visible(False)
    for ax in axes[-_grid(len(levels))[1] :]:
        ax.set_xlabel("time (s)")
    _shade(axes, windows)
    _save(fig, path, title)


def _per_joint(
    path: Path,
    title: str,
    names: Sequence[str],
    unit: str,
    series: Sequence[tuple[str, dict[str, Any], FloatArray, FloatArray | None]],
    *,
    windows: Windows = (),
) -> None:
    """One axis per coordinate; ``series``: (label, plot kwargs, t, values (m, len(names)));
    ``windows``: the fault plan's windows, shaded."""
    rows, cols = _grid(len(names))
    fig, axes = _figure(rows, cols)
    for j, (ax, name) in enumerate(zip(axes, names, strict=False)):
        for label, kw, t, v in series:
            if v is not None and v.shape[1] > j and _finite(v[:, j]):
                ax.plot(*_thin(t, v[:, j]), label=label, **kw)
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(alpha=0.3)
        if j == 0:  # the same lines on every axis: one legend
            _legend(ax)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    for ax in axes[-cols:]:
        ax.set_xlabel("time (s)")
    _shade(axes, windows)
    _save(fig, path, title)


def _count_label(y: float, _pos: int | None = None) -> str:
    """A tick label of a count axis: "1", "10", "1000" ("0.1" below one)."""
    return f"{y:.0f}" if y >= 1 else f"{y:g}"


def timing_plot(
    path: Path,
    title: str,
    timing: Mapping[str, FloatArray],
    baseline_us: FloatArray | None,
    period_s: float,
    *,
    realtime: bool = False,
    windows: Windows = (),
) -> Figure:
    """Per timing figure (µs) a row: its histogram (log counts) and its per-cycle time series, so
    outliers show where they happened. The histogram's range ends above the 99.9th percentile:
    the cycles beyond it are drawn in its last bin, counted in the legend, never dropped. In a
    realtime run the RPDO latency is drawn against its deadline (the next SYNC, one period)."""
    panels = [
        ("sync_lateness_us", "SYNC lateness (µs)"),
        ("tpdo_latency_us", "TPDO latency: SYNC to last TPDO (µs)"),
        ("compute_us", "compute: estimator + law (µs)"),
        ("rpdo_latency_us", "RPDO latency: SYNC to last RPDO (µs)"),
    ]
    panels = [(k, lab) for k, lab in panels if k in timing and np.size(timing[k])]
    fig, flat = _figure(max(1, len(panels)), 2, height=2.0, sharex=False, gap_in=0.65)
    for row, (key, label) in enumerate(panels):
        ax, series = flat[2 * row], flat[2 * row + 1]
        raw = np.asarray(timing[key], dtype=float)
        v = raw[np.isfinite(raw)]
        if v.size and np.ptp(v) == 0:
            ax.text(
                0.5,
                0.5,
                f"all {v.size} cycles at {v[0]:.3g} µs\n(lockstep: no wall-clock schedule)",
                ha="center",
                va="center",
                transform=ax.transAxes,
                fontsize=9,
            )
            ax.set_xticks([])
            ax.set_yticks([])
        elif v.size:
            top = float(np.percentile(v, 99.9)) * 1.15 + 1e-9
            bins = np.linspace(min(0.0, float(v.min())), top, 60)
            over = int(np.sum(v > top))
            ax.hist(
                np.clip(v, bins[0], top),
                bins=bins.tolist(),
                color=_BUS,
                alpha=0.75,
                label="this run"
                + (f"; {over} cycle(s) above {_us(top)} in the last bin" if over else ""),
            )
            if key == "sync_lateness_us" and _finite(baseline_us):
                b = np.asarray(baseline_us, dtype=float)
                ax.hist(
                    np.clip(b, bins[0], top),
                    bins=bins.tolist(),
                    histtype="step",
                    color="black",
                    lw=1.2,
                    label=f"machine baseline (bare loop), p99 {_us(float(np.percentile(b, 99)))}",
                )
            p50, p99 = np.percentile(v, [50, 99])
            ax.axvline(p50, color="0.3", ls="--", lw=1, label=f"p50 {_us(p50)}")
            ax.axvline(p99, color=_LIMIT, ls=":", lw=1, label=f"p99 {_us(p99)}")
            if realtime and key == "rpdo_latency_us":
                ax.axvline(period_s * 1e6, color=_LIMIT, lw=1.5, label="deadline (one period)")
            ax.set_yscale("log")
            ax.yaxis.set_minor_locator(NullLocator())  # minor log ticks: half the drawing time
            # counts as plain numbers (1, 10, 100): the log axis's default labels are mathtext
            # (10^k), whose parser costs 0.05-0.1 s to set up in the process drawing this plot
            ax.yaxis.set_major_formatter(FuncFormatter(_count_label))
        ax.set_xlabel(label)
        ax.set_ylabel("cycles")
        ax.grid(alpha=0.3)
        _legend(ax)
        t = np.arange(raw.size) * period_s
        series.plot(*_thin(t, raw), color=_BUS, lw=0.6)
        if realtime and key == "rpdo_latency_us":
            series.axhline(period_s * 1e6, color=_LIMIT, lw=1.2, label="deadline (one period)")
        if v.size and np.ptp(v) > 0:
            worst = int(np.nanargmax(raw))
            series.plot(
                t[worst], raw[worst], "o", color=_LIMIT, ms=4, label=f"max {_us(raw[worst])}"
            )
        series.set_xlabel("time (s)")
        series.set_ylabel("µs")
        series.grid(alpha=0.3)
        _legend(series)
    for ax in flat[2 * len(panels) :]:
        ax.set_visible(False)
    _shade(flat[1 : 2 * len(panels) : 2], windows)  # the time series, not the histograms
    _save(fig, path, title)
    return fig


def bus_load_plot(
    path: Path,
    title: str,
    load_pct: FloatArray,
    period_s: float,
    spec: Mapping[str, float],
    *,
    windows: Windows = (),
) -> None:
    """The modelled bus load of each SYNC cycle (%), its mean and the spec's limits; the fault
    plan's ``windows`` shaded (in cycles)."""
    fig, (ax,) = _figure(1, height=3.0)
    k = np.arange(len(load_pct))
    ax.plot(*_thin(k, load_pct), color=_BUS, lw=0.8, label="modelled load of the cycle")
    mean = float(np.mean(load_pct))
    ax.axhline(mean, color="0.3", ls="--", lw=1, label=f"mean {mean:.1f} %")
    ax.axhline(100.0, color="black", lw=1, label="100 %: the period is full")
    if "bus_load_mean_pct_max" in spec:
        ax.axhline(
            spec["bus_load_mean_pct_max"],
            color=_LIMIT,
            ls=":",
            lw=1.2,
            label=f"mean limit {spec['bus_load_mean_pct_max']:g} %",
        )
    if "bus_load_peak_pct_max" in spec and spec["bus_load_peak_pct_max"] != 100.0:
        ax.axhline(
            spec["bus_load_peak_pct_max"],
            color=_LIMIT,
            ls="-.",
            lw=1.2,
            label=f"peak limit {spec['bus_load_peak_pct_max']:g} %",
        )
    ax.set_ylim(0, max(105.0, float(np.max(load_pct)) * 1.05))
    ax.set_xlim(0, max(1, len(k) - 1))
    ax.set_xlabel(f"SYNC cycle (period {period_s * 1e3:.3g} ms), frames log from its first SYNC")
    ax.set_ylabel("bus load (%) at 1 Mbit/s")
    ax.grid(alpha=0.3)
    _legend(ax, loc="center right")
    _shade([ax], windows, scale=1.0 / period_s)
    _save(fig, path, title)


def mechanism_plot(
    path: Path,
    title: str,
    mech: Mechanism,
    t: FloatArray,
    q: FloatArray,
    tip_ref: FloatArray | None = None,
    snapshots: int = 4,
) -> None:
    """The mechanism at ``snapshots`` instants (darker is later) and the tool tip's path."""
    fig, (ax,) = _figure(1, height=5.2, width=WIDTH_IN, right_in=2.6, sharex=False)
    rows = np.linspace(0, len(q) - 1, snapshots).round().astype(int)
    cmap = colormaps["Blues"]
    d = drawing(mech, q[0])
    for s in d.frame:
        ax.plot(s[:, 0], s[:, 1], color="0.4", lw=3, solid_capstyle="round")
    if len(d.ground):
        ax.plot(d.ground[:, 0], d.ground[:, 1], "s", color="0.3", ms=6, label="frame pivots")
    for i, r in enumerate(rows):
        d = drawing(mech, q[r])
        c = cmap(0.35 + 0.65 * i / max(1, snapshots - 1))
        for k, s in enumerate([*d.links, *d.tool]):
            # each instant named once, in the legend: labels at the tips overlapped wherever the
            # mechanism barely moves (a balancing gymnast)
            ax.plot(s[:, 0], s[:, 1], color=c, lw=2, label=f"t = {t[r]:.2f} s" if k == 0 else None)
        ax.plot(d.joints[:, 0], d.joints[:, 1], "o", color=c, ms=3)
    tips = [tip(mech, qk) for qk in q[:: max(1, len(q) // 400)]]
    if tips[0] is not None:
        path_xy = np.array(tips)
        ax.plot(path_xy[:, 0], path_xy[:, 1], color="tab:orange", lw=1.5, label="tip path (true)")
    if tip_ref is not None:
        ax.plot(tip_ref[:, 0], tip_ref[:, 1], color=_LIMIT, ls="--", lw=1.2, label="tip reference")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m, up)")
    ax.grid(alpha=0.3)
    _legend(ax, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    _save(fig, path, title)


# -- one run ---------------------------------------------------------------------------------------
@_rendered
def run_plots(
    out_dir: Path,
    variant: Variant,
    spec: Mapping[str, float],
    run: RunData,
    *,
    title: str,
    plant: CoupledPlant,
    law: LawReference | None = None,
    offline: RunData | None = None,
    fault_windows: Windows = (),
) -> list[Plot]:
    """Draw every plot of ``run`` (beside ``offline`` where given) into ``out_dir``.

    Parameters
    ----------
    out_dir : Path
        Created if missing; one ``<plot>.png`` per plot.
    variant : Variant
        The scenario variant run (plant, metrics, period).
    spec : mapping
        The scenario's ``[spec]`` targets (drawn where they apply).
    run, offline : RunData
    title : str
        The run, written under every figure.
    plant : CoupledPlant
        The variant's plant model, as the run built it (its mechanism draws the motion).
    law : LawReference, optional
        What the law followed, as the run recorded it (see :mod:`hil.results.references`).
    fault_windows : sequence of (float, float or None, str)
        The fault plan's windows (start s, end s or None: to the end, kind), shaded on every
        plot over time.

    The figures are drawn and saved at the end, shared out among two processes where the
    machine has two CPUs (:func:`rendering`, :func:`draw_later`).

    Returns
    -------
    list of Plot
        In the order a report shows them.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    mech = plant.mechanism
    names = list(mech.joint_names)
    drives = [names[j] for j in mech.actuated]
    tr = run.trace
    t = np.asarray(tr.t, dtype=float)
    plots: list[Plot] = []
    if len(t) < 2:
        return plots
    law = law.for_cycles(len(t)) if law is not None else None
    ref = law.series(mech.n, tr.q_meas) if law is not None else None

    def target(name: str, caption: str) -> tuple[Path, str]:
        p = out_dir / f"{name}.png"
        plots.append(Plot(name, p, caption))
        return p, f"{caption}\n{title}"

    lab = run.label
    beside: list[tuple[str, Any]] = [] if offline is None else [(offline.label, offline.trace)]
    dashed: dict[str, Any] = {"color": _OFFLINE, "lw": 1.1, "ls": "--"}
    thick: dict[str, Any] = {"color": _TRUE, "lw": 3.0, "alpha": 0.55}
    thin: dict[str, Any] = {"color": _BUS, "lw": 1.1}
    if variant.metrics.kind == "step" and law is not None:
        levels = law.step_levels(tr.q_meas)
        if variant.metrics.joints:
            levels = [lv for lv in levels if names[lv.joint] in variant.metrics.joints]
        if levels:
            runs = [(f"{lab}: measured", _BUS, "-", t, tr.q_meas)]
            runs += [(f"{o}: measured", _OFFLINE, "--", ot.t, ot.q_meas) for o, ot in beside]
            draw_later(
                len(levels),
                step_response_plot,
                *target("step_response", "Step response against the specification's targets"),
                names,
                levels,
                runs,
                spec,
                variant.metrics.settle_band,
                [m for m in run.metrics if m.get("kind") == "step"],
                windows=fault_windows,
            )
    series: list[tuple[str, dict[str, Any], FloatArray, FloatArray | None]] = [
        ("true", thick, t, tr.q_true),
        (f"{lab}: measured", thin, t, tr.q_meas),
        ("reference", {"color": _REF, "lw": 0.9, "ls": ":"}, t, ref),
    ]
    series += [(f"{o}: measured", dashed, ot.t, ot.q_meas) for o, ot in beside]
    w = fault_windows
    draw_later(
        len(names),
        _per_joint,
        *target("angles", "Joint angles over time"),
        names,
        "rad",
        series,
        windows=w,
    )
    series = [("true", thick, t, tr.qd_true), (f"{lab}: Kalman estimate", thin, t, tr.v_kf)]
    series += [(f"{o}: true", dashed, ot.t, ot.qd_true) for o, ot in beside]
    draw_later(
        len(names),
        _per_joint,
        *target("velocities", "Joint velocities over time"),
        names,
        "rad/s",
        series,
        windows=w,
    )
    series = [
        (f"{lab}: commanded", thin, t, tr.tau_cmd),
        ("measured (drive's torque actual value)", {"color": _FD, "lw": 0.9}, t, tr.tau_meas),
    ]
    if _finite(run.tau_true):
        series.insert(0, ("applied (true)", thick, t, run.tau_true))
    series += [(f"{o}: commanded", dashed, ot.t, ot.tau_cmd) for o, ot in beside]
    draw_later(
        len(drives),
        _per_joint,
        *target("torques", "Joint torques over time"),
        drives,
        "N·m",
        series,
        windows=w,
    )
    if _finite(tr.current) and plant.servo:
        cur = np.full((len(t), len(drives)), np.nan)
        cur[:, plant.servo] = tr.current[:, : len(plant.servo)]
        draw_later(
            len(drives),
            _per_joint,
            *target("currents", "Motor currents over time (true)"),
            drives,
            "A",
            [("motor current", thin, t, cur)],
            windows=w,
        )
    draw_later(
        2 * len(names),
        velocity_estimate_plot,
        *target("velocity_estimate", "Velocity estimates against the true velocity"),
        names,
        t,
        tr.qd_true,
        tr.v_kf,
        tr.v_fd,
        nis=_nis_of(tr, mech.n),
        windows=w,
    )
    timing = dict(run.timing) or {"compute_us": np.asarray(tr.compute_s) * 1e6}
    draw_later(
        8,
        timing_plot,
        *target("timing", "Per-cycle timing (histograms and time series)"),
        timing,
        run.baseline_us,
        variant.control.period_s,
        realtime=run.realtime,
        windows=w,
    )
    if _finite(run.bus_load_pct):
        draw_later(
            1,
            bus_load_plot,
            *target("bus_load", "Modelled bus load per SYNC cycle"),
            np.asarray(run.bus_load_pct, dtype=float),
            variant.control.period_s,
            spec,
            windows=w,
        )
    q_draw = tr.q_true if _finite(tr.q_true) else tr.q_meas
    good = np.all(np.isfinite(q_draw), axis=1)
    if mech.n > 1 and good.sum() >= 2:  # a bare shaft has nothing to show
        tip_ref = law.tip_pose if law is not None else None
        draw_later(
            1,
            mechanism_plot,
            *target("mechanism", "The mechanism at a few instants, and the tool tip's path"),
            mech,
            t[good],
            q_draw[good],
            tip_ref,
        )
    return plots


def _nis_of(tr: Any, n: int) -> FloatArray | None:
    """The trace's NIS per joint (shape (m, n)), None where it has none."""
    nis = getattr(tr, "nis", None)
    return nis if nis is not None and np.ndim(nis) == 2 and np.shape(nis)[1] == n else None


def velocity_estimate_plot(
    path: Path,
    title: str,
    names: Sequence[str],
    t: FloatArray,
    truth: FloatArray,
    kalman: FloatArray,
    fd: FloatArray,
    *,
    nis: FloatArray | None = None,
    windows: Windows = (),
) -> None:
    """Per coordinate: the estimates on the truth (left) and their errors (right), rad/s; on
    the right the ratio of the RMS errors and, with ``nis`` (shape like ``kalman``), the
    filter's NIS mean and its share inside the 95 % χ² bounds."""
    n = len(names)
    fig, flat = _figure(n, 2, height=2.2, width=WIDTH_IN * 1.25, col_gap_in=1.2, top_in=1.0)
    axes = [flat[2 * j : 2 * j + 2] for j in range(n)]
    for j, name in enumerate(names):
        left, right = axes[j]
        e_kf, e_fd = kalman[:, j] - truth[:, j], fd[:, j] - truth[:, j]
        rms_kf, rms_fd = (format_value(rms(e), " rad/s") for e in (e_kf, e_fd))
        left.plot(*_thin(t, truth[:, j]), color=_TRUE, lw=3.0, alpha=0.55, label="true")
        left.plot(*_thin(t, fd[:, j]), color=_FD, lw=0.7, alpha=0.8, label="finite difference")
        left.plot(*_thin(t, kalman[:, j]), color=_KF, lw=1.2, label="Kalman")
        left.set_ylabel(f"{name} (rad/s)")
        right.plot(
            *_thin(t, e_fd), color=_FD, lw=0.7, alpha=0.8, label=f"finite difference, RMS {rms_fd}"
        )
        right.plot(*_thin(t, e_kf), color=_KF, lw=1.2, label=f"Kalman, RMS {rms_kf}")
        right.axhline(0.0, color="black", lw=0.6)
        r_kf, r_fd = rms(e_kf), rms(e_fd)
        note = f"Kalman / finite difference {format_value(r_kf / r_fd)}" if r_kf and r_fd else ""
        f = nis_figures(nis[:, j] if nis is not None else None)
        if f["nis_mean"] is not None:
            note += (
                f"; NIS mean {format_value(f['nis_mean'])}, "
                f"{format_value(f['nis_in_bounds_pct'], ' %')} in its 95 % bounds"
            )
        if note:
            right.text(0.01, 0.04, note, transform=right.transAxes, fontsize=7, va="bottom")
        right.set_ylabel(f"{name} error (rad/s)")
        for ax in (left, right):
            ax.grid(alpha=0.3)
            _legend(ax, loc="upper right")
    axes[-1][0].set_xlabel("time (s)")
    axes[-1][1].set_xlabel("time (s)")
    axes[0][0].set_title("estimates and the true velocity", fontsize=9)
    axes[0][1].set_title("estimate − true", fontsize=9)
    _shade(flat, windows)
    _save(fig, path, title)


def variants_plot(
    out_dir: Path,
    variants: Sequence[Variant],
    traces: Mapping[str, Any],
    laws: Mapping[str, LawReference],
    spec: Mapping[str, float],
    *,
    title: str,
    plants: Mapping[str, CoupledPlant],
) -> Plot | None:
    """The step responses of all step variants side by side (one axis per stepped joint).

    ``laws``: what each variant's law followed (recorded with its run); ``plants``: each
    variant's plant model, as its run built it.
    """
    steps = [v for v in variants if v.metrics.kind == "step" and v.name in traces]
    if len(steps) < 2:
        return None
    v0 = steps[0]
    mech = plants[v0.name].mechanism
    tr0 = traces[v0.name]
    law0 = laws.get(v0.name)
    if law0 is None:
        return None
    levels = law0.step_levels(tr0.q_meas)
    if not levels:
        return None
    colours = colormaps["tab10"]
    runs = [
        (v.name, colours(i), "-", traces[v.name].t, traces[v.name].q_meas)
        for i, v in enumerate(steps)
    ]
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "step_response_variants.png"
    step_response_plot(path, title, mech.joint_names, levels, runs, spec, v0.metrics.settle_band)
    return Plot("step_response_variants", path, "Step responses of every variant")


def markdown(plots: Sequence[Plot], relative_to: Path) -> list[str]:
    """Markdown lines: a caption and an image link per plot (paths relative to the report)."""
    lines: list[str] = []
    for p in plots:
        rel = p.path.relative_to(relative_to).as_posix()
        lines += [f"### {p.caption}", "", f"![{p.caption}]({rel})", ""]
    return lines
