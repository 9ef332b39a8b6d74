"""``hil sweep`` end to end: real ``hil run`` processes on Dask (the embedded LocalCluster, and a
``dask scheduler`` with a ``dask worker`` started here on 127.0.0.1), a point killed under the
sweep, Ctrl-C, ``--resume``, and a bad point refused before anything runs. Every process the
sweep started is looked for by pid (and start time) after it ends: none may be left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import psutil  # type: ignore[import-untyped,unused-ignore]
import pytest

from hil.results.rundir import PROGRESS

REPO = Path(__file__).resolve().parents[3]
MOTOR = REPO / "scenarios" / "motor_step.toml"
pytestmark = pytest.mark.slow


def _sweep_file(tmp: Path, duration: float, rates: str = "[1000.0, 500.0]") -> Path:
    path = tmp / "motor.toml"
    path.write_text(
        f'scenario = "{MOTOR}"\nvariant = "fuzzy_pid"\n'
        f'[set]\n"control.duration_s" = {duration}\n'
        '[axes]\n"controller.params.fuzzy.Ku" = [0.4, 0.2]\n'
        f'"control.rate_hz" = {rates}\n'
    )
    return path


class _Watch:
    """Every descendant of a process, sampled every 50 ms while it runs: (pid, start time)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.seen: dict[tuple[int, float], str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                kids = psutil.Process(self.pid).children(recursive=True)
            except psutil.NoSuchProcess:
                return
            for k in kids:
                try:
                    self.seen[k.pid, k.create_time()] = " ".join(k.cmdline())[:160]
                except psutil.Error:
                    continue
            self._stop.wait(0.05)

    def left(self, within_s: float = 5.0) -> list[str]:
        """The descendants still alive ``within_s`` after the call (zombies are gone)."""
        self._stop.set()
        self._thread.join()
        deadline = time.monotonic() + within_s
        while True:
            alive = []
            for (pid, started), cmd in self.seen.items():
                try:
                    p = psutil.Process(pid)
                    if p.create_time() == started and p.status() != psutil.STATUS_ZOMBIE:
                        alive.append(f"{pid}: {cmd}")
                except psutil.NoSuchProcess:
                    continue
            if not alive or time.monotonic() > deadline:
                return alive
            time.sleep(0.1)


def _start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "hil", "sweep", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # a Ctrl-C goes to its process group, as a terminal's would
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


def _rows(out: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return list(pq.read_table(out / "sweep.parquet").to_pylist())


def _same(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows without what depends on where and when they ran."""
    drop = ("run_dir", "host", "wall_s")
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


@pytest.fixture(scope="module")
def embedded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str, int]:
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "out"
    proc = _start(str(_sweep_file(tmp, 0.3)), "--workers", "2", "--out", str(out))
    watch = _Watch(proc.pid)
    stdout, stderr = proc.communicate(timeout=240)
    assert not watch.left(), "processes left after the sweep"
    return out, stdout, stderr, proc.returncode


def test_four_points_on_the_embedded_cluster_each_a_row_of_its_own_report(
    embedded: tuple[Path, str, str, int],
) -> None:
    out, _, stderr, code = embedded
    assert code == 0, stderr
    assert "embedded Dask LocalCluster of 2 workers" in stderr
    assert "4/4 points" in stderr
    rows = _rows(out)
    assert [r["point"] for r in rows] == ["p0000", "p0001", "p0002", "p0003"]
    assert [(r["axis.controller.params.fuzzy.Ku"], r["axis.control.rate_hz"]) for r in rows] == [
        (0.4, 1000.0),
        (0.4, 500.0),
        (0.2, 1000.0),
        (0.2, 500.0),
    ]
    for r in rows:
        report = json.loads((Path(r["run_dir"]) / "report.json").read_text())
        assert report["mode"] == "lockstep"
        assert report["plots"] == []  # no plots for a point
        assert r["outcome"] == report["outcome"] == "ok"
        (m,) = report["metrics"]
        assert r["metric.step.shaft.overshoot_pct"] == m["overshoot_pct"]
        assert r["metric.step.shaft.rise_time_s"] == m["rise_time_s"]
        for v in report["verdicts"]:
            assert r[f"verdict.{v['target']}"] == v["pass"]
        assert r["passed"] == all(v["pass"] for v in report["verdicts"])
        assert report["period_s"] == pytest.approx(1.0 / r["axis.control.rate_hz"])
    # the axes change the figures: the points are not one run four times
    assert len({r["metric.step.shaft.overshoot_pct"] for r in rows}) == 4
    assert rows[0]["passed"]  # the nominal point (paper 000's tuning) passes
    csv_lines = (out / "sweep.csv").read_text().splitlines()
    assert len(csv_lines) == 5
    sweep = json.loads((out / "sweep.json").read_text())
    margins = {(m["axis"], m["side"]): m for m in sweep["margins"]}
    ku = margins["controller.params.fuzzy.Ku", "down"]
    # read off the rows: the nominal passes; 0.2 (rate at nominal) passes or not, as its row says
    assert ku["last_pass"] == (0.2 if rows[2]["passed"] else 0.4)
    rate = margins["control.rate_hz", "down"]
    assert rate["last_pass"] == (500.0 if rows[1]["passed"] else 1000.0)
    md = (out / "sweep.md").read_text()
    assert "The nominal point passes every target." in md
    assert "## Margins" in md
    for f in ("against_controller_params_fuzzy_Ku.png", "against_control_rate_hz.png"):
        assert (out / "plots" / f).stat().st_size > 1000
    assert (out / "plots" / "pass_fail.png").exists()


def test_the_same_sweep_through_a_running_dask_scheduler_gives_the_same_rows(
    embedded: tuple[Path, str, str, int], tmp_path: Path
) -> None:
    dask = Path(sys.executable).with_name("dask")
    file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen(
        [str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
         "--scheduler-file", str(file)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = subprocess.Popen(
            [str(dask), "worker", "--scheduler-file", str(file), "--nworkers", "1",
             "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"],
            stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        )  # fmt: skip
        out = tmp_path / "out"
        proc = _start(str(_sweep_file(tmp_path, 0.3)), "--scheduler", address, "--out", str(out))
        _, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stderr
        assert f"the Dask cluster at {address} (1 workers)" in stderr
        assert _same(_rows(out)) == _same(_rows(embedded[0]))
    finally:
        for p in (worker, scheduler):
            if p is not None:
                p.terminate()
                p.wait(30)


def test_a_point_killed_under_the_sweep_is_a_row_with_its_error_and_the_sweep_goes_on(
    tmp_path: Path,
) -> None:
    out = tmp_path / "out"
    proc = _start(str(_sweep_file(tmp_path, 2.0)), "--workers", "2", "--out", str(out))
    watch = _Watch(proc.pid)
    victim = str(out / "points" / "p0001" / "scenario.toml")
    progress = out / "points" / "p0001" / "run" / PROGRESS
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        for p in psutil.process_iter(["pid", "cmdline"]):
            cmd = p.info["cmdline"] or []
            if victim in cmd and "run" in cmd and progress.exists():  # the loop is running
                p.kill()
                killed = p.pid
                break
        time.sleep(0.05)
    assert killed is not None, "the point's hil run was not seen running"
    _, stderr = proc.communicate(timeout=240)
    assert not watch.left(), "processes left after the sweep"
    assert proc.returncode == 0, stderr  # the nominal point (p0000) passes
    rows = {r["point"]: r for r in _rows(out)}
    assert set(rows) == {"p0000", "p0001", "p0002", "p0003"}
    assert rows["p0001"]["outcome"] == "failed"
    assert rows["p0001"]["error"] == "hil run was killed by SIGKILL"
    assert rows["p0001"]["passed"] is False
    assert all(rows[p]["outcome"] == "ok" for p in ("p0000", "p0002", "p0003"))
    assert (
        "`p0001` (controller.params.fuzzy.Ku=0.4, control.rate_hz=500.0): hil run was "
        in (out / "sweep.md").read_text()
    )


def test_ctrl_c_cancels_the_running_points_leaves_no_process_and_resume_finishes(
    tmp_path: Path,
) -> None:
    out = tmp_path / "out"
    sweep = _sweep_file(tmp_path, 2.0, rates="[1000.0, 500.0, 250.0]")  # six points
    proc = _start(str(sweep), "--workers", "2", "--out", str(out))
    watch = _Watch(proc.pid)
    deadline = time.monotonic() + 120
    running = None
    while time.monotonic() < deadline and proc.poll() is None:
        done = {p.parent.name for p in out.glob("points/*/row.json")}
        running = [
            p.parent.parent.name
            for p in out.glob(f"points/*/run/{PROGRESS}")
            if p.parent.parent.name not in done
        ]
        if done and running:
            break
        time.sleep(0.05)
    assert running, "no point was seen running after one was done"
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C at the terminal: the whole process group
    _, stderr = proc.communicate(timeout=120)
    assert not watch.left(), "processes left after Ctrl-C"
    assert proc.returncode == 130, stderr
    assert "interrupted: cancelling the points still running" in stderr
    first = {r["point"]: r for r in _rows(out)}
    assert 1 <= len(first) < 6
    # the points still queued never started (two workers: at most two runs were in flight)
    started = {p.parent.name for p in out.glob("points/*/run")}
    assert len(started) <= len(first) + 2
    assert len(started) < 6
    md = (out / "sweep.md").read_text()
    assert f"**Interrupted**: {len(first)} of 6 points ran" in md
    # a cancelled point's run was stopped (SIGTERM), not killed: it still wrote its report (an
    # "ok" one where its loop had ended by then), and it has no row: --resume runs it again
    for name in running:
        if name not in first:
            report = json.loads((out / "points" / name / "run" / "report.json").read_text())
            assert report["outcome"] in ("ok", "failed")
            assert not (out / "points" / name / "row.json").exists()
    again = _start(str(sweep), "--workers", "2", "--out", str(out), "--resume")
    watch = _Watch(again.pid)
    _, stderr = again.communicate(timeout=240)
    assert not watch.left()
    assert again.returncode == 0, stderr
    assert f"6 points, {len(first)} done before (--resume)" in stderr
    rows = {r["point"]: r for r in _rows(out)}
    assert len(rows) == 6
    for name, r in first.items():  # the points done before were not run again
        assert rows[name]["wall_s"] == r["wall_s"]


def test_a_bad_point_is_named_before_anything_runs(tmp_path: Path) -> None:
    path = _sweep_file(tmp_path, 0.3, rates="[1000.0, 0.5]")
    out = tmp_path / "out"
    proc = _start(str(path), "--workers", "1", "--out", str(out))
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert "problem(s) in its points, nothing ran" in stderr
    assert (
        "point p0001 (controller.params.fuzzy.Ku=0.4, control.rate_hz=0.5): its scenario: "
        "control.rate_hz: (=0.5) must be" in stderr
    )
    assert "point p0000" not in stderr
    assert not out.exists()  # nothing ran, nothing is left: the same --out works again
    out.mkdir()
    (out / "x").write_text("")
    again = _start(str(path), "--workers", "1", "--out", str(out))
    _, stderr = again.communicate(timeout=120)
    assert again.returncode == 2
    assert "not empty; give --resume" in stderr


def test_refine_bisects_the_margin_within_the_tolerance_in_a_bounded_number_of_runs(
    tmp_path: Path,
) -> None:
    path = tmp_path / "ku.toml"
    path.write_text(
        f'scenario = "{MOTOR}"\nvariant = "fuzzy_pid"\n'
        '[axes]\n"controller.params.fuzzy.Ku" = [0.4, 0.3]\n'  # 0.3: the rise time fails
    )
    out = tmp_path / "out"
    proc = _start(
        str(path), "--workers", "2", "--out", str(out),
        "--refine", "controller.params.fuzzy.Ku", "--tolerance", "0.02",
    )  # fmt: skip
    _, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 0, stderr
    rows = _rows(out)
    grid = {r["axis.controller.params.fuzzy.Ku"]: r["passed"] for r in rows if not r["refined"]}
    assert grid == {0.4: True, 0.3: False}
    refined = [r for r in rows if r["refined"]]
    # 0.1 wide, halved until at most 0.02: three midpoints (0.35, then 0.325 or 0.375, ...)
    assert len(refined) == 3
    assert refined[0]["axis.controller.params.fuzzy.Ku"] == pytest.approx(0.35)
    (m,) = json.loads((out / "sweep.json").read_text())["margins"][:1]
    assert m["refined"] is True
    assert abs(m["last_pass"] - m["first_fail"]) <= 0.02
    # the bracket is what the runs said: the last pass passed, the first fail failed
    by_value = {r["axis.controller.params.fuzzy.Ku"]: r["passed"] for r in rows}
    assert by_value[m["last_pass"]] is True
    assert by_value[m["first_fail"]] is False
    assert 0.3 <= m["first_fail"] < m["last_pass"] <= 0.4


def test_a_failing_nominal_point_is_said_first_and_exits_3(tmp_path: Path) -> None:
    path = tmp_path / "bad_nominal.toml"
    path.write_text(
        f'scenario = "{MOTOR}"\nvariant = "fuzzy_pid"\n'
        '[axes]\n"controller.params.fuzzy.Ku" = [0.2]\n'  # the rise time fails at 0.2
    )
    out = tmp_path / "out"
    proc = _start(str(path), "--workers", "1", "--out", str(out))
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 3, stderr
    assert "the nominal point fails" in stdout
    md = (out / "sweep.md").read_text().splitlines()
    assert md[2].startswith("**The nominal point fails** (p0000: rise_time_s_max")


def test_resume_refuses_a_directory_of_another_sweep_text(tmp_path: Path) -> None:
    from hil.commands.sweep import _prepare_out
    from hil.core.errors import ConfigError
    from hil.core.sweep import load_sweep

    path = _sweep_file(tmp_path, 0.3)
    sweep = load_sweep(path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps({"sweep_text": path.read_text() + "# edited\n"}))
    with pytest.raises(ConfigError, match="made by another text of"):
        _prepare_out(out, sweep, path.read_text(), sweep.points(), resume=True)
    with pytest.raises(ConfigError, match="nothing to resume there"):
        _prepare_out(tmp_path / "empty", sweep, path.read_text(), sweep.points(), resume=True)
