"""A sweep's results: one row per point, the tables (Parquet, CSV), the margins and sweep.md.

A row (:func:`row_of`) has ``axis.<dotted key>`` per axis, ``seed``, ``outcome`` (``ok`` or
``failed``, as in report.json), ``error``, ``run_dir``, ``metric.<kind>.<joint>.<figure>`` for
every figure of the report's metrics (``all`` for a metric of the whole mechanism, as
``balance``), ``verdict.<target>`` (True where every verdict of that ``[spec]`` target passed)
and ``value.<target>`` (the judged figure, where the target judged one), and beside them the
point's name, the host that ran it, its exit status, its wall time and ``passed`` (the run went
well and every target passed: ``hil run``'s exit status 0).

The margin of an axis (:func:`margins`) is read on its line through the nominal point (every
other axis at its nominal value, the first of its list): on each side of the nominal value, the
farthest value up to which every tested value passes (all seeds), and the first that fails. It
assumes nothing between two tested values: :func:`margins` says so where a value past the first
failing one passes again (the figure is not monotone there), and bisection (``hil sweep
--refine``) narrows the step between the last passing and the first failing value, assuming the
pass/fail boundary is one step (as the lockstep delay staircase is: a TPDO delay below the
cycle's slack changes nothing, one past it costs a whole period).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "Margin",
    "margins",
    "passes_by_value",
    "row_of",
    "write_markdown",
    "write_tables",
]

SWEEP_PARQUET = "sweep.parquet"
SWEEP_CSV = "sweep.csv"
SWEEP_MD = "sweep.md"
PLOTS_DIR = "plots"
#: report metric keys that name the metric rather than give a figure
_NOT_FIGURES = ("kind", "controller", "variant", "joint", "quantity", "reference")
#: the leading columns, in this order; then metric.*, verdict.*, value.* (sorted within)
LEAD = (
    "seed",
    "outcome",
    "passed",
    "error",
    "run_dir",
    "point",
    "refined",
    "host",
    "exit_status",
    "wall_s",
)


def row_of(
    values: Mapping[str, Any],
    seed: int | None,
    point: str,
    result: Mapping[str, Any],
    *,
    labels: Sequence[str] = (),
    refined: bool = False,
) -> dict[str, Any]:
    """The row of one point from :func:`hil.processes.sweep_point.run_point`'s result.

    ``labels``: the variant's label names, which the report's metrics carry beside the figures
    (they are not figures)."""
    row: dict[str, Any] = {f"axis.{k}": v for k, v in values.items()}
    report = result.get("report")
    ok = isinstance(report, Mapping) and report.get("outcome") == "ok"
    row.update(
        seed=seed,
        outcome="ok" if ok else "failed",
        error=result.get("error"),
        run_dir=result.get("run_dir"),
        point=point,
        refined=refined,
        host=result.get("host"),
        exit_status=result.get("exit_status"),
        wall_s=result.get("wall_s"),
    )
    verdicts: dict[str, bool] = {}
    judged: dict[str, list[Any]] = {}
    if isinstance(report, Mapping):
        for m in report.get("metrics") or []:
            joint = m.get("joint") or "all"
            for k, v in m.items():
                if k in _NOT_FIGURES or k in labels or isinstance(v, str):
                    continue
                if v is None or isinstance(v, bool | int | float):
                    row[f"metric.{m.get('kind', 'metric')}.{joint}.{k}"] = v
        for v in report.get("verdicts") or []:
            target = str(v.get("target"))
            verdicts[target] = verdicts.get(target, True) and bool(v.get("pass"))
            judged.setdefault(target, []).append(v.get("value"))
    for t, passed in verdicts.items():
        row[f"verdict.{t}"] = passed
    for t, vals in judged.items():
        if len(vals) == 1 and (vals[0] is None or isinstance(vals[0], int | float)):
            row[f"value.{t}"] = vals[0]
    row["passed"] = bool(ok and result.get("exit_status") == 0 and all(verdicts.values()))
    return row


def columns(rows: Sequence[Mapping[str, Any]], axes: Sequence[str]) -> list[str]:
    """Every row's columns in the tables' order: axes, the lead columns, then metric.*,
    verdict.* (in the reports' order) and value.*."""
    seen: dict[str, None] = {}
    for r in rows:
        seen.update(dict.fromkeys(r))
    rest = [c for c in seen if not c.startswith("axis.") and c not in LEAD]
    metric = sorted(c for c in rest if c.startswith("metric."))
    verdict = [c for c in rest if c.startswith("verdict.")]
    value = [c for c in rest if c.startswith("value.")]
    other = [c for c in rest if c not in (*metric, *verdict, *value)]
    return [*(f"axis.{a}" for a in axes), *LEAD, *metric, *verdict, *value, *other]


def _cell(v: Any) -> Any:
    """A CSV cell: lists and tables as JSON, None as empty."""
    if v is None:
        return ""
    if isinstance(v, list | dict):
        return json.dumps(v)
    return v


def write_tables(out: Path, rows: Sequence[Mapping[str, Any]], axes: Sequence[str]) -> None:
    """``sweep.parquet`` (pyarrow) and ``sweep.csv`` in ``out``, one row per point."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = columns(rows, axes)
    data: dict[str, list[Any]] = {c: [r.get(c) for r in rows] for c in cols}
    arrays = {}
    for c, vals in data.items():
        try:
            arrays[c] = pa.array(vals)
        except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed types: as JSON text
            arrays[c] = pa.array([None if v is None else json.dumps(v) for v in vals])
    pq.write_table(pa.table(arrays), out / SWEEP_PARQUET)
    with (out / SWEEP_CSV).open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in cols])


def _key(v: Any) -> str:
    return json.dumps(v, sort_keys=True)


def on_line(
    rows: Sequence[Mapping[str, Any]], axis: str, nominal: Mapping[str, Any]
) -> list[Mapping[str, Any]]:
    """The rows with every axis but ``axis`` at its nominal value."""
    others = {k: _key(v) for k, v in nominal.items() if k != axis}
    return [r for r in rows if all(_key(r.get(f"axis.{k}")) == v for k, v in others.items())]


def nominal_points(
    rows: Sequence[Mapping[str, Any]], nominal: Mapping[str, Any]
) -> list[Mapping[str, Any]]:
    """The rows of the nominal point (every axis at its nominal value; one per seed), not a
    refinement's."""
    want = {k: _key(v) for k, v in nominal.items()}
    return [
        r
        for r in rows
        if not r.get("refined") and all(_key(r.get(f"axis.{k}")) == v for k, v in want.items())
    ]


def passes_by_value(
    rows: Sequence[Mapping[str, Any]], axis: str, nominal: Mapping[str, Any]
) -> dict[str, tuple[Any, bool]]:
    """On ``axis``'s line: each value (by its JSON) -> (the value, every seed's run passed)."""
    out: dict[str, tuple[Any, bool]] = {}
    for r in on_line(rows, axis, nominal):
        v = r.get(f"axis.{axis}")
        k = _key(v)
        out[k] = (v, out.get(k, (v, True))[1] and bool(r.get("passed")))
    return out


@dataclass
class Margin:
    """The margin of one axis on one side of the nominal value (``up``: larger values)."""

    axis: str
    side: str
    nominal: Any
    #: the farthest value up to which every tested value passes (None: the nominal fails)
    last_pass: Any = None
    #: the first tested value past it that fails (None: none failed, the margin is a bound)
    first_fail: Any = None
    #: tested values past ``first_fail`` that pass again (the figure is not monotone)
    passes_again: list[Any] = field(default_factory=list)
    tested: int = 0
    refined: bool = False

    def describe(self) -> str:
        if self.last_pass is None:
            return f"the nominal value {self.nominal!r} fails"
        if self.first_fail is None:
            return f">= {self.last_pass!r} (every value tested passes, {self.tested} values)"
        s = f"{self.last_pass!r} (first failing value: {self.first_fail!r}"
        s += ", refined by bisection)" if self.refined else ")"
        if self.passes_again:
            s += f"; not monotone: {', '.join(map(repr, self.passes_again))} pass again"
        return s

    def as_dict(self) -> dict[str, Any]:
        return {
            "axis": self.axis,
            "side": self.side,
            "nominal": self.nominal,
            "last_pass": self.last_pass,
            "first_fail": self.first_fail,
            "passes_again": self.passes_again,
            "tested": self.tested,
            "refined": self.refined,
            "text": self.describe(),
        }


def margins(
    rows: Sequence[Mapping[str, Any]], axis: str, nominal: Mapping[str, Any]
) -> list[Margin]:
    """The margins of a numeric ``axis``: one per side of the nominal value with tested values
    (``up``, ``down``); a side without values has none."""
    by = passes_by_value(rows, axis, nominal)
    nom = nominal[axis]
    if _key(nom) not in by:  # the nominal point did not run (an interrupted sweep): no margin
        return []
    nom_pass = by[_key(nom)][1]
    out = []
    for side, sign in (("up", 1), ("down", -1)):
        vals = sorted(
            ((v, p) for v, p in by.values() if (v - nom) * sign > 0),
            key=lambda vp: abs(vp[0] - nom),
        )
        if not vals:
            continue
        m = Margin(axis, side, nom, tested=len(vals) + 1)
        if nom_pass:
            m.last_pass = nom
            for i, (v, p) in enumerate(vals):
                if not p:
                    m.first_fail = v
                    m.passes_again = [w for w, q in vals[i + 1 :] if q]
                    break
                m.last_pass = v
        out.append(m)
    return out


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def write_plots(
    out: Path, rows: Sequence[Mapping[str, Any]], axes: Sequence[Any], nominal: Mapping[str, Any]
) -> list[tuple[str, str]]:
    """Each figure (metric.*, value.*) against each numeric axis (one figure per axis, a panel
    per figure, a line per combination of the other axes, failed points crossed) and, for two
    axes or more, the pass/fail map of the first two (others at nominal). Returns
    ``[(file relative to out, caption)]``."""
    import matplotlib

    matplotlib.use("Agg")

    from hil.results.plots import rendering

    (out / PLOTS_DIR).mkdir(exist_ok=True)
    with rendering():  # the figures saved at its end, shared out among the CPUs
        return _draw_plots(out, rows, axes, nominal)


def _draw_plots(
    out: Path, rows: Sequence[Mapping[str, Any]], axes: Sequence[Any], nominal: Mapping[str, Any]
) -> list[tuple[str, str]]:
    import matplotlib.pyplot as plt

    from hil.results.plots import save_figure

    made = []
    figures = [
        c
        for c in columns(rows, [a.key for a in axes])
        if c.startswith(("metric.", "value.")) and any(_finite(r.get(c)) for r in rows)
    ]
    numeric = [a for a in axes if a.numeric]
    for a in numeric:
        if not figures:
            break
        n = len(figures)
        ncols = min(3, n)
        nrows = math.ceil(n / ncols)
        # fixed margins, in inches, in place of a layout engine: "constrained" measured every
        # tick label's box again and was half of the drawing time (14 panels: 1.0 of 1.9 s)
        w, h = 4.2 * ncols, 2.8 * nrows
        fig, grid = plt.subplots(nrows, ncols, figsize=(w, h), squeeze=False)
        fig.subplots_adjust(
            left=0.75 / w, right=1 - 0.2 / w, bottom=0.55 / h, top=1 - 0.6 / h,
            wspace=0.3, hspace=0.65,
        )  # fmt: skip
        others = [b.key for b in axes if b.key != a.key]
        groups: dict[str, list[Mapping[str, Any]]] = {}
        for r in rows:
            groups.setdefault(_key([r.get(f"axis.{k}") for k in others]), []).append(r)
        for ax, col in zip(grid.flat, figures, strict=False):
            for gkey, grows in groups.items():
                pts = sorted(
                    (r[f"axis.{a.key}"], r.get(col), bool(r.get("passed")))
                    for r in grows
                    if _finite(r.get(f"axis.{a.key}")) and _finite(r.get(col))
                )
                if not pts:
                    continue
                label = ", ".join(f"{k}={v}" for k, v in zip(others, json.loads(gkey), strict=True))
                ax.plot([p[0] for p in pts], [p[1] for p in pts], ".-", label=label or None)
                bad = [p for p in pts if not p[2]]
                if bad:
                    ax.plot([p[0] for p in bad], [p[1] for p in bad], "x", color="red", ms=8)
            ax.axvline(nominal[a.key], color="grey", lw=0.8, ls=":")
            ax.set_title(col.split(".", 1)[1], fontsize=8)
            ax.set_xlabel(a.key, fontsize=8)
            ax.tick_params(labelsize=7)
        for ax in list(grid.flat)[n:]:
            ax.set_visible(False)
        if len(groups) > 1 and len(groups) <= 8:
            grid.flat[0].legend(fontsize=6)
        fig.suptitle(f"figures against {a.key} (red x: a target failed)", fontsize=10)
        name = f"{PLOTS_DIR}/against_{a.key.replace('.', '_')}.png"
        save_figure(fig, out / name, dpi=90)
        plt.close(fig)
        made.append((name, f"every figure against {a.key}"))
    if len(axes) >= 2:
        a, b = axes[0], axes[1]
        rest = {k: v for k, v in nominal.items() if k not in (a.key, b.key)}
        sel = [r for r in rows if all(_key(r.get(f"axis.{k}")) == _key(v) for k, v in rest.items())]
        # a numeric axis in the order of its values (its list may go both ways from nominal)
        a_vals = sorted(a.values) if a.numeric else list(a.values)
        b_vals = sorted(b.values) if b.numeric else list(b.values)
        status: dict[tuple[int, int], bool] = {}
        for r in sel:
            try:
                i = [_key(v) for v in a_vals].index(_key(r.get(f"axis.{a.key}")))
                j = [_key(v) for v in b_vals].index(_key(r.get(f"axis.{b.key}")))
            except ValueError:  # a refinement's value: not on the grid
                continue
            status[i, j] = status.get((i, j), True) and bool(r.get("passed"))
        import numpy as np

        grid_v = np.full((len(b_vals), len(a_vals)), np.nan)
        for (i, j), p in status.items():
            grid_v[j, i] = 1.0 if p else 0.0
        fig, ax = plt.subplots(
            figsize=(1.0 + 0.6 * len(a_vals), 1.2 + 0.45 * len(b_vals)), layout="constrained"
        )
        from matplotlib.colors import ListedColormap

        ax.imshow(
            grid_v,
            cmap=ListedColormap(["#d62728", "#2ca02c"]),
            vmin=0,
            vmax=1,
            origin="lower",
            aspect="auto",
        )
        ax.set_xticks(range(len(a_vals)), [str(v) for v in a_vals], fontsize=7, rotation=45)
        ax.set_yticks(range(len(b_vals)), [str(v) for v in b_vals], fontsize=7)
        ax.set_xlabel(a.key, fontsize=8)
        ax.set_ylabel(b.key, fontsize=8)
        ax.set_title("pass (green) / fail (red); blank: not run", fontsize=9)
        name = f"{PLOTS_DIR}/pass_fail.png"
        save_figure(fig, out / name, dpi=90)
        plt.close(fig)
        made.append((name, f"pass/fail map of {a.key} and {b.key}"))
    return made


def write_markdown(
    out: Path,
    *,
    title: str,
    header: Sequence[str],
    rows: Sequence[Mapping[str, Any]],
    axes: Sequence[Any],
    nominal: Mapping[str, Any],
    margin_list: Sequence[Margin],
    notes: Sequence[str] = (),
) -> None:
    """``sweep.md``: what ran, whether the nominal point passes (first), the margins, the plots,
    the failed points with their errors, and every row's axes and verdict."""
    plots: list[tuple[str, str]] = []
    plot_error = None
    try:
        plots = write_plots(out, rows, axes, nominal)
    except Exception as err:  # the tables and the margins stand without the plots
        plot_error = f"{type(err).__name__}: {err}"
    lines = [f"# {title}", ""]
    nominal_rows = nominal_points(rows, nominal)
    if not nominal_rows:
        lines += ["**The nominal point did not run.**", ""]
    elif not all(r.get("passed") for r in nominal_rows):
        why = "; ".join(
            f"{r['point']}: "
            + (
                r.get("error")
                or ", ".join(c[8:] for c, v in r.items() if c.startswith("verdict.") and v is False)
            )
            for r in nominal_rows
            if not r.get("passed")
        )
        lines += [f"**The nominal point fails** ({why}): every margin below is undefined.", ""]
    else:
        lines += ["The nominal point passes every target.", ""]
    lines += [*header, *notes, ""]
    done = sum(1 for r in rows)
    failed = sum(1 for r in rows if not r.get("passed"))
    crashed = sum(1 for r in rows if r.get("outcome") != "ok")
    lines += [
        f"{done} runs: {done - failed} passed every target, {failed} did not "
        f"({crashed} of them failed as runs).",
        "",
        "## Margins",
        "",
        "On each axis's line through the nominal point (the other axes at nominal): the farthest "
        "value up to which every tested value passes every target (all seeds). Values between two "
        "tested ones are not known; `--refine AXIS --tolerance X` bisects between the last passing "
        "and the first failing value, which assumes one pass/fail boundary there.",
        "",
        "| axis | side | nominal | margin |",
        "| --- | --- | --- | --- |",
    ]
    for m in margin_list:
        lines.append(f"| `{m.axis}` | {m.side} | {m.nominal!r} | {m.describe()} |")
    if not margin_list:
        lines.append("| — | — | — | no numeric axis with values on its line |")
    lines.append("")
    if plots:
        lines += ["## Plots", ""]
        for f, caption in plots:
            lines += [f"![{caption}]({f})", ""]
    elif plot_error:
        lines += [f"No plots: {plot_error}", ""]
    bad = [r for r in rows if r.get("error")]
    if bad:
        lines += ["## Points that failed as runs", ""]
        for r in bad:
            lines.append(f"- `{r['point']}` ({_axes_text(r, axes)}): {r['error']}")
        lines.append("")
    lines += [
        "## Points",
        "",
        "| point | "
        + " | ".join(f"`{a.key}`" for a in axes)
        + " | seed | passed | failed targets |",
    ]
    lines.append("| --- " * (len(axes) + 4) + "|")
    for r in rows:
        failed_t = [c[8:] for c, v in r.items() if c.startswith("verdict.") and v is False]
        seed = "" if r.get("seed") is None else r["seed"]
        why = ", ".join(failed_t) or ("(run failed)" if r.get("outcome") != "ok" else "")
        cells = [r["point"], *(str(r.get(f"axis.{a.key}")) for a in axes), seed]
        cells += ["yes" if r.get("passed") else "no", why]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    (out / SWEEP_MD).write_text("\n".join(lines) + "\n", encoding="utf-8")


def _axes_text(r: Mapping[str, Any], axes: Sequence[Any]) -> str:
    return ", ".join(f"{a.key}={r.get(f'axis.{a.key}')!r}" for a in axes)
