"""The report's plots: written, not trivial, and the targets drawn where they apply."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.image import imread

from hil.core.config import load_scenario
from hil.processes.offline import run_variant
from hil.results.figures import figures
from hil.results.plots import (
    RunData,
    markdown,
    mechanism_plot,
    run_plots,
    step_response_plot,
    timing_plot,
    variants_plot,
)

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"
PNG = b"\x89PNG\r\n\x1a\n"


def _short(name: str, duration: float) -> Any:
    sc = load_scenario(SCENARIOS / name)
    return sc, [
        dataclasses.replace(v, control=dataclasses.replace(v.control, duration_s=duration))
        for v in sc.variants
    ]


def _is_png(path: Path, min_bytes: int = 15_000) -> bool:
    data = path.read_bytes()
    return data.startswith(PNG) and len(data) > min_bytes


@pytest.fixture(scope="module")
def motor() -> tuple[Any, Any, Any, Any]:
    sc, variants = _short("motor_step.toml", 0.2)
    v = variants[0]
    run = run_variant(v)
    return sc, v, run.trace, run


def test_offline_run_gets_every_plot(tmp_path: Path, motor: Any) -> None:
    sc, v, tr, run = motor
    metrics, _ = figures(v, tr, run.plant, run.reference)
    plots = run_plots(
        tmp_path / "plots",
        v,
        sc.spec,
        RunData("offline", tr, metrics=metrics),
        title="t",
        plant=run.plant,
        law=run.reference,
    )
    names = [p.name for p in plots]
    assert names == [
        "step_response",
        "angles",
        "velocities",
        "torques",
        "currents",
        "velocity_estimate",
        "timing",
    ]  # no bus load offline; a bare shaft has no mechanism to draw
    for p in plots:
        assert _is_png(p.path), p.path
    lines = markdown(plots, tmp_path)
    assert "![Step response against the specification's targets](plots/step_response.png)" in lines


def test_bus_data_add_the_bus_plots_and_the_offline_run(tmp_path: Path, motor: Any) -> None:
    sc, v, tr, run = motor
    rng = np.random.default_rng(0)
    m = len(tr.t)
    timing = {
        k: rng.gamma(4.0, 50.0, m)
        for k in ("sync_lateness_us", "tpdo_latency_us", "compute_us", "rpdo_latency_us")
    }
    bus = RunData(
        "over the bus (realtime)",
        tr,
        tau_true=tr.tau_meas,
        timing=timing,
        baseline_us=rng.gamma(3.0, 20.0, m),
        bus_load_pct=25 + rng.random(m),
        realtime=True,
    )
    plots = run_plots(
        tmp_path,
        v,
        sc.spec,
        bus,
        title="t",
        plant=run.plant,
        law=run.reference,
        offline=RunData("off", tr),
    )
    names = {p.name for p in plots}
    assert {"timing", "bus_load", "step_response"} <= names
    for p in plots:
        assert _is_png(p.path), p.path


def test_the_step_targets_are_drawn(tmp_path: Path, motor: Any) -> None:
    """The same response with and without the spec's targets: the pixels differ where the
    overshoot limit and the rise-time limit are drawn."""
    sc, _, tr, run = motor
    mech = run.plant.mechanism
    levels = run.reference.step_levels(tr.q_meas)
    assert [(lv.initial, lv.final) for lv in levels] == [(0.0, 1.0)]
    runs = [("run", "tab:blue", "-", tr.t, tr.q_meas)]
    for name, spec in (("with", sc.spec), ("without", {})):
        step_response_plot(
            tmp_path / f"{name}.png", "t", mech.joint_names, levels, runs, spec, 0.02
        )
    assert sc.spec["overshoot_pct_max"] == 20.0
    a, b = imread(tmp_path / "with.png"), imread(tmp_path / "without.png")
    assert a.shape == b.shape
    red = (a[..., 0] > 0.7) & (a[..., 1] < 0.3) & (a[..., 2] < 0.3)  # tab:red limit lines
    red_without = (b[..., 0] > 0.7) & (b[..., 1] < 0.3) & (b[..., 2] < 0.3)
    assert red_without.sum() == 0
    assert red.sum() > 200


def test_variants_side_by_side(tmp_path: Path) -> None:
    sc, variants = _short("motor_step.toml", 0.1)
    runs = {v.name: run_variant(v) for v in variants}
    traces = {name: r.trace for name, r in runs.items()}
    laws = {name: r.reference for name, r in runs.items()}
    plants = {name: r.plant for name, r in runs.items()}
    plot = variants_plot(tmp_path, variants, traces, laws, sc.spec, title="t", plants=plants)
    assert plot is not None
    assert _is_png(plot.path)
    one = variants_plot(tmp_path, variants[:1], traces, laws, sc.spec, title="t", plants=plants)
    assert one is None  # nothing to set beside


def test_mechanism_plot_for_the_excavator(tmp_path: Path) -> None:
    _, variants = _short("excavator_dig.toml", 0.1)
    v = variants[0]
    run = run_variant(v)
    tr = run.trace
    tip = run.reference.tip_pose
    assert tip is not None
    assert run.reference.tip_path is not None
    mechanism_plot(tmp_path / "m.png", "t", run.plant.mechanism, tr.t, tr.q_true, tip)
    assert _is_png(tmp_path / "m.png")


def test_bus_run_report_links_its_plots(motor_bus_run: Any) -> None:
    report, out = motor_bus_run
    files = [p["file"] for p in report["plots"]]
    assert {"plots/step_response.png", "plots/timing.png", "plots/bus_load.png"} <= set(files)
    md = (out / "report.md").read_text()
    for f in files:
        assert f"]({f})" in md
        assert _is_png(out / f)


def test_drawing_solves_once_and_gives_what_the_mechanism_gives() -> None:
    """The drawing's joints and tip, and :func:`hil.results.drawing.tip`, are bit for bit the
    mechanism's own ``joints(q)`` and ``tip_pose(q)``."""
    from hil.results.drawing import drawing, tip
    from plant_emulator.mechanisms import Excavator, Gymnast

    rng = np.random.default_rng(0)
    exc = Excavator()
    home = exc.home
    for dq in rng.uniform(-0.25, 0.25, (200, 3)):
        q = home + dq
        try:
            pts = exc.joints(q)
        except Exception:  # not assembled there
            continue
        d = drawing(exc, q)
        np.testing.assert_array_equal(d.joints, pts[[1, 2, 4, 5, 7, 8]])
        np.testing.assert_array_equal(d.ground, pts[[0, 3, 6]])
        np.testing.assert_array_equal(d.tip, exc.tip_pose(q)[:2])
        np.testing.assert_array_equal(tip(exc, q), d.tip)
    gym = Gymnast()
    for q in rng.uniform(-1.0, 1.0, (20, gym.n)):
        d = drawing(gym, q)
        np.testing.assert_array_equal(d.joints, gym.joints(q)[1:])
        np.testing.assert_array_equal(tip(gym, q), d.tip)


def test_timing_plot_counts_its_overflow_and_shows_the_outlier_in_time(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    lateness = rng.gamma(4.0, 5.0, 5000)
    lateness[3210] = 50_000.0  # one stall of 50 ms, far beyond the 99.9th percentile
    fig = timing_plot(
        tmp_path / "timing.png",
        "t",
        {"sync_lateness_us": lateness, "rpdo_latency_us": rng.gamma(4.0, 50.0, 5000)},
        None,
        1e-3,
        realtime=True,
    )
    assert _is_png(tmp_path / "timing.png")
    hist, series = fig.axes[0], fig.axes[1]
    legend = hist.get_legend()
    assert legend is not None
    labels = [t.get_text() for t in legend.get_texts()]
    assert any("1 cycle(s) above" in lab for lab in labels), labels
    (line, marker) = series.get_lines()[:2]
    assert np.size(line.get_xdata()) == 5000  # every cycle, none clipped
    assert np.ravel(marker.get_xdata())[0] == pytest.approx(3.21)
    assert np.ravel(marker.get_ydata())[0] == 50_000.0


def _spans(ax: Any) -> list[tuple[float, float]]:
    """The x extent (data units) of each shaded span on ``ax``."""
    out = []
    for p in ax.patches:
        xs = p.get_patch_transform().transform(p.get_path().vertices)[:, 0]
        out.append((float(xs.min()), float(xs.max())))
    return out


def test_fault_windows_are_shaded_on_the_time_series(tmp_path: Path) -> None:
    """A fault plan's windows on the timing plot: shaded on every time series (seconds), not on
    the histograms (µs); an open window reaches the right edge."""
    rng = np.random.default_rng(2)
    timing = {k: rng.gamma(4.0, 5.0, 1000) for k in ("sync_lateness_us", "compute_us")}
    windows = [(0.2, 0.3, "drive_fault"), (0.7, None, "load_torque")]
    fig = timing_plot(tmp_path / "t.png", "t", timing, None, 1e-3, windows=windows)
    hist0, series0, hist1, series1 = fig.axes[:4]
    for series in (series0, series1):
        spans = _spans(series)
        assert spans[0] == pytest.approx((0.2, 0.3))
        assert spans[1][0] == pytest.approx(0.7)
        assert spans[1][1] == pytest.approx(series.get_xlim()[1])
    for hist in (hist0, hist1):  # the histograms' bars are patches too: none spans 0.2..0.3
        assert (0.2, 0.3) not in [tuple(round(x, 6) for x in s) for s in _spans(hist)]
    texts = [t.get_text().strip() for t in series0.texts]
    assert texts == ["drive_fault", "load_torque"]


def test_a_long_line_is_drawn_thinned_keeping_every_spike_and_gap() -> None:
    """:func:`hil.results.plots._thin`: a line past MAX_LINE_POINTS keeps each bucket's lowest
    and highest sample, in time order; a short one is drawn whole."""
    from hil.results.plots import MAX_LINE_POINTS, _thin

    t = np.arange(600_000) * 1e-3
    y = np.sin(t)
    y[123_457] = 50.0  # one cycle's spike
    y[300_000:300_500] = np.nan  # a gap
    tt, yy = _thin(t, y)
    assert len(tt) <= MAX_LINE_POINTS
    assert np.all(np.diff(tt) > 0)
    assert np.nanmax(yy) == 50.0
    assert tt[np.nanargmax(yy)] == t[123_457]
    assert np.isnan(yy).any()
    assert np.nanmin(yy) == pytest.approx(-1.0, abs=1e-6)
    short_t, short_y = _thin(t[:1000], y[:1000])
    assert short_t is not None
    assert np.array_equal(short_y, y[:1000])


def test_figures_a_failing_child_was_to_save_are_saved_by_the_parent(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """:func:`hil.results.plots.rendering` with two processes: the forked child's share is
    saved again by the parent when the child fails, so every figure is there; none is left as a
    zombie."""
    import os

    from matplotlib.figure import Figure

    import hil.results.plots as plots

    parent = os.getpid()
    marks = tmp_path / "marks"
    marks.mkdir()
    out = tmp_path / "plots"
    out.mkdir()
    saved_by: dict[str, int] = {}
    real = Figure.savefig

    def savefig(self: Figure, path: Any, **kw: Any) -> None:
        if os.getpid() != parent:
            (marks / Path(path).name).touch()  # the child tried this one
            raise OSError(28, "No space left on device")  # the child fails
        saved_by[Path(path).name] = os.getpid()
        real(self, path, **kw)

    monkeypatch.setattr(Figure, "savefig", savefig)
    with plots.rendering(workers=2):
        for k in range(4):
            fig = Figure(figsize=(2, 2))
            for _ in range(k + 1):
                fig.add_subplot(k + 1, 1, _ + 1).plot([0, 1], [0, k])
            plots._save(fig, out / f"f{k}.png", f"figure {k}")
    assert sorted(p.name for p in out.iterdir()) == [f"f{k}.png" for k in range(4)]
    assert len(list(marks.iterdir())) == 1  # the child had a share (the first it tried)
    assert set(saved_by.values()) == {parent}
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)  # no child left to reap


def _drawn(path: Path, k: int, marks: Path, fail_in_child_of: int | None) -> None:
    """A plot function for :func:`hil.results.plots.draw_later`: ``k + 1`` axes, its drawing
    process marked (``marks/<name>.<pid>``); a child of ``fail_in_child_of`` fails (ENOSPC)."""
    import os

    from matplotlib.figure import Figure

    import hil.results.plots as plots

    (marks / f"{path.name}.{os.getpid()}").touch()
    if fail_in_child_of is not None and os.getpid() != fail_in_child_of:
        raise OSError(28, "No space left on device")
    fig = Figure(figsize=(2, 2))
    for i in range(k + 1):
        fig.add_subplot(k + 1, 1, i + 1).plot([0, 1], [0, k])
    plots._save(fig, path, f"figure {k}")


@pytest.mark.parametrize("child_fails", [False, True])
def test_drawings_are_shared_out_and_a_failing_childs_are_drawn_by_the_parent(
    tmp_path: Path, child_fails: bool
) -> None:
    """:func:`hil.results.plots.draw_later` inside :func:`rendering` with two processes: the
    drawing itself (not only the saving) is shared out, the heaviest first: a forked child
    draws its share; when it fails, the parent draws that share again, so every plot is there;
    no child is left to reap."""
    import os

    import hil.results.plots as plots

    parent = os.getpid()
    marks, out = tmp_path / "marks", tmp_path / "plots"
    marks.mkdir()
    out.mkdir()
    with plots.rendering(workers=2):
        for k in range(4):
            plots.draw_later(
                k + 1, _drawn, out / f"f{k}.png", k, marks, parent if child_fails else None
            )
        assert not list(marks.iterdir())  # nothing drawn yet
    assert sorted(p.name for p in out.iterdir()) == [f"f{k}.png" for k in range(4)]
    by: dict[str, set[int]] = {}
    for m in marks.iterdir():
        name, pid = m.name.rsplit(".", 1)
        by.setdefault(name, set()).add(int(pid))
    child = {pid for pids in by.values() for pid in pids} - {parent}
    assert len(child) == 1  # one child drew (or tried) its share
    # the heaviest (4 axes) to one process, the next (3) to the other: f3 and f2 apart
    assert by["f3.png"] != by["f2.png"]
    if child_fails:  # what the child tried was drawn again here
        assert all(parent in pids for pids in by.values())
    else:
        assert all(len(pids) == 1 for pids in by.values())
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)
