"""Which CPUs a lockstep run's two polling processes get: the least busy between two samples of
``/proc/stat`` (the real file, and files written here with known ticks), and ``--cpu`` refused
where the process may not run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.core.errors import ConfigError
from hil.processes.clock import cpu_times, cpus_held, least_busy_cpus, pin_to_cpu

REPO = Path(__file__).resolve().parents[3]


def _stat(path: Path, rows: dict[int, tuple[int, int]]) -> Path:
    """A /proc/stat with ``cpuN user nice system idle iowait irq softirq steal`` lines: ``rows``
    gives each CPU's (busy, idle) ticks, busy as user time."""
    lines = ["cpu  1 2 3 4 5 6 7 8 0 0"]  # the sum line: not a CPU
    lines += [f"cpu{n} {busy} 0 0 {idle} 0 0 0 0 0 0" for n, (busy, idle) in rows.items()]
    lines += ["intr 12345", "ctxt 99", "btime 1"]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return path


def test_cpu_times_reads_the_per_cpu_lines(tmp_path: Path) -> None:
    times = cpu_times(_stat(tmp_path / "stat", {0: (10, 90), 1: (50, 50), 3: (0, 7)}))
    assert times == {0: (10, 100), 1: (50, 100), 3: (0, 7)}
    assert cpu_times(tmp_path / "missing") is None


def test_the_machines_own_stat() -> None:
    times = cpu_times()
    assert times is not None
    assert set(os.sched_getaffinity(0)) <= set(times)
    assert all(0 <= busy <= total for busy, total in times.values())


def test_the_least_busy_pair_of_the_allowed_cpus(tmp_path: Path) -> None:
    before = cpu_times(_stat(tmp_path / "a", {0: (0, 0), 1: (0, 0), 2: (0, 0), 3: (0, 0)}))
    # CPU 0 fully busy (another run's poller), 1 half, 2 idle, 3 a tenth
    after = cpu_times(_stat(tmp_path / "b", {0: (100, 0), 1: (50, 50), 2: (0, 100), 3: (10, 90)}))
    assert least_busy_cpus(before, after, {0, 1, 2, 3}) == [2, 3]
    assert least_busy_cpus(before, after, {0, 1, 3}) == [3, 1]
    assert least_busy_cpus(before, after, {0, 1}) == [1, 0]
    assert least_busy_cpus(before, after, {2}) is None  # one CPU: nothing to pin apart
    assert least_busy_cpus(before, after, {2, 7}) is None  # 7 is in neither sample
    assert least_busy_cpus(None, after, {0, 1}) is None
    # no tick between the samples: the lower numbers
    assert least_busy_cpus(after, after, {3, 1, 2}) == [1, 2]


def test_pin_to_a_cpu_this_process_may_not_run_on_is_refused() -> None:
    allowed = sorted(os.sched_getaffinity(0))
    with pytest.raises(ConfigError, match=rf"--cpu {max(allowed) + 1}: not one of the CPUs"):
        pin_to_cpu(max(allowed) + 1)
    assert sorted(os.sched_getaffinity(0)) == allowed  # nothing changed


def test_hil_emulate_names_a_bad_cpu() -> None:
    bad = max(os.sched_getaffinity(0)) + 1
    out = subprocess.run(
        [sys.executable, "-m", "hil", "emulate", "--cpu", str(bad), "--bus", "loopback:pin-test"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert out.returncode == 2
    assert f"--cpu {bad}: not one of the CPUs this process may run on" in out.stderr


def _proc(root: Path, pid: int, argv: list[str], cpus: str) -> None:
    d = root / str(pid)
    d.mkdir()
    (d / "cmdline").write_bytes(b"\0".join(a.encode() for a in argv) + b"\0")
    (d / "status").write_text(f"Name:\tpython\nCpus_allowed_list:\t{cpus}\n", encoding="ascii")


def test_cpus_other_runs_hold(tmp_path: Path) -> None:
    """A hil process pinned to one CPU holds it (a forked child keeps `hil run`'s command
    line; the console script too); a hil process on several CPUs, another program pinned to
    one, and what cannot be read hold none."""
    _proc(tmp_path, 101, ["/venv/bin/python", "-m", "hil", "run", "s.toml"], "3")
    _proc(tmp_path, 102, ["/venv/bin/hil", "emulate", "--cpu", "5"], "5")
    _proc(tmp_path, 103, ["/venv/bin/python", "-m", "hil", "record"], "0-1")
    _proc(tmp_path, 104, ["/usr/bin/other", "hilly"], "2")
    (tmp_path / "105").mkdir()  # gone meanwhile: no files
    (tmp_path / "self").mkdir()
    assert cpus_held(tmp_path) == {3, 5}
    assert cpus_held(tmp_path / "missing") == set()


def test_a_pinned_hil_process_on_this_machine_is_seen() -> None:
    cpu = min(os.sched_getaffinity(0))
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "hil"])
    try:
        os.sched_setaffinity(proc.pid, {cpu})
        assert cpu in cpus_held()
    finally:
        proc.kill()
        proc.wait()
