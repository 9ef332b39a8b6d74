"""The recorder: every frame into BLF/ASC through python-can, clean stops, SIGKILL, drop counts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from hil.core.errors import ConfigError
from hil.processes.frames_recorder import record
from hil.results.frames_log import RecorderSummary
from hil.results.rundir import sidecar_path
from hil.transport.bus import BusSpec, open_bus, run_bus_spec
from hil.transport.loopback import LoopbackBus


def fresh_spec() -> BusSpec:
    return run_bus_spec(BusSpec("loopback", "rec"))


def std(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)


def numbered(i: int) -> can.Message:
    return std(0x181, i.to_bytes(4, "big"))


def send_bursts(spec: BusSpec, n_bursts: int, per_burst: int) -> None:
    """``n_bursts`` datagrams of ``per_burst`` numbered frames each (:func:`numbered`, 0 on)."""
    with open_bus(spec) as bus:
        assert isinstance(bus, LoopbackBus)
        for b in range(n_bursts):
            bus.send_many([numbered(b * per_burst + i) for i in range(per_burst)])


def stop_recorder(
    proc: subprocess.Popen[str], sig: signal.Signals = signal.SIGTERM, timeout: float = 60.0
) -> tuple[str, str]:
    """``sig`` to the recorder, then its output once it exited."""
    proc.send_signal(sig)
    return proc.communicate(timeout=timeout)


def kill_if_running(proc: subprocess.Popen[str]) -> None:
    """A test's last word on its recorder: killed (and reaped) where it still runs."""
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


def wait_for(predicate: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


def start_recorder(spec: BusSpec, log: Path, ready: Path, *extra: str) -> subprocess.Popen[str]:
    """``hil record`` on ``spec`` into ``log`` (and ``extra`` arguments), once it is ready."""
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "hil", "record"),
            *("--bus", str(spec), "--out", str(log), "--ready-file", str(ready), *extra),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    try:
        wait_for(
            lambda: ready.exists() or proc.poll() is not None, 20.0, "the recorder's ready file"
        )
    except AssertionError:
        kill_if_running(proc)
        raise
    assert proc.poll() is None, proc.communicate()
    return proc


def read_log(log: Path) -> list[can.Message]:
    # ASCReader gives times relative to the first frame unless asked for absolute ones
    kwargs = {"relative_timestamp": False} if log.suffix == ".asc" else {}
    return list(can.LogReader(log, **kwargs))


def sample_frames() -> list[can.Message]:
    return [
        std(0x080),
        std(0x181, bytes([1, 2, 3, 4, 5, 6, 7, 8])),
        can.Message(arbitration_id=0x1ABCDE0, is_extended_id=True, data=b"\xaa\x55\x00"),
        can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
        can.Message(
            arbitration_id=0x123,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(range(64)),
        ),
        can.Message(is_error_frame=True, arbitration_id=0x004, data=bytes(8)),
    ]


def key(msg: can.Message) -> tuple[object, ...]:
    data = b"" if msg.is_error_frame or msg.is_remote_frame else bytes(msg.data)
    return (
        msg.is_error_frame,
        msg.arbitration_id if not msg.is_error_frame else None,
        msg.is_extended_id if not msg.is_error_frame else None,
        msg.is_remote_frame,
        msg.is_fd,
        msg.bitrate_switch,
        data,
    )


@pytest.mark.parametrize(("suffix", "sig"), [(".blf", signal.SIGTERM), (".asc", signal.SIGINT)])
def test_hil_record_logs_every_frame_and_stops_cleanly(
    tmp_path: Path, suffix: str, sig: signal.Signals
) -> None:
    spec = fresh_spec()
    log, ready = tmp_path / f"frames{suffix}", tmp_path / "ready.json"
    proc = start_recorder(spec, log, ready)
    try:
        assert json.loads(ready.read_text())["pid"] == proc.pid
        sent = sample_frames()
        with open_bus(spec) as bus:
            wall0, mono0 = time.time(), time.monotonic()
            for msg in sent:
                bus.send(msg)
            wall1, mono1 = time.time(), time.monotonic()
        time.sleep(0.3)
        out, err = stop_recorder(proc, sig, timeout=10)
    finally:
        kill_if_running(proc)
    assert proc.returncode == 0, err
    assert "ready, listening on" in out
    assert f"{len(sent)} frames" in out
    logged = read_log(log)
    assert [key(m) for m in logged] == [key(m) for m in sent]
    slack = 2e-3 if suffix == ".asc" else 1e-6  # ASC keeps the start time to the millisecond
    assert all(wall0 - slack <= m.timestamp <= wall1 + slack for m in logged)
    summary = json.loads(sidecar_path(log).read_text())
    assert summary["complete"] is True
    assert summary["frames"] == len(sent)
    assert summary["kernel_drops"] == 0
    assert summary["sequence_gaps"] == 0
    assert summary["lost"] == 0
    # the monotonic receive time of a frame: its wall-clock timestamp minus the offset
    first_mono = summary["first_frame"] - summary["wall_minus_monotonic_start"]
    assert mono0 - 1e-3 <= first_mono <= mono1 + 1e-3
    if suffix == ".asc":
        assert f"hil recorder: {len(sent)} frames from {spec}" in log.read_text()


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_sigkilled_recorder_leaves_a_readable_log(tmp_path: Path, suffix: str) -> None:
    spec = fresh_spec()
    log, ready = tmp_path / f"killed{suffix}", tmp_path / "ready.json"
    proc = start_recorder(spec, log, ready)
    first_batch = 300
    try:
        with open_bus(spec) as bus:
            t0 = time.time()
            for i in range(first_batch):
                bus.send(numbered(i))
            # flushed as it goes: the log holds them while the recorder still runs
            wait_for(lambda: len(read_log(log)) == first_batch, 5.0, "the first frames in the log")
            # then a stream of about 0.3 s (several flush intervals), killed two thirds in
            for i in range(first_batch, first_batch + 3000):
                bus.send(numbered(i))
                time.sleep(1e-4)
                if i == first_batch + 2000:
                    proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=10)
    finally:
        kill_if_running(proc)
    assert proc.returncode == -signal.SIGKILL
    logged = read_log(log)  # must not raise
    counters = [int.from_bytes(m.data, "big") for m in logged]
    assert counters == list(range(len(counters)))  # a clean prefix of what was sent
    assert len(counters) > first_batch  # frames of the stream flushed before the kill
    assert abs(logged[0].timestamp - t0) < 5.0  # absolute wall-clock times survive the kill
    summary = json.loads(sidecar_path(log).read_text())
    assert summary["complete"] is False


def test_a_recorder_behind_the_bus_logs_its_whole_backlog_at_the_stop(tmp_path: Path) -> None:
    """A recorder that fell seconds behind the bus (stopped here with SIGSTOP, as a loaded
    machine starves it) and is stopped at once after it is continued still reads every frame
    queued in its socket before it ends: all of them in the log, in order, the summary complete
    with nothing lost (a drain cut at 0.5 s left such a backlog unread, the log said complete)."""
    spec = fresh_spec()
    log, ready = tmp_path / "frames.blf", tmp_path / "ready.json"
    proc = start_recorder(spec, log, ready)
    n_bursts, per_burst = 25_000, 8  # 200,000 frames: seconds of draining on a 2-core VM
    try:
        proc.send_signal(signal.SIGSTOP)
        send_bursts(spec, n_bursts, per_burst)
        proc.send_signal(signal.SIGCONT)
        _, err = stop_recorder(proc)
    finally:
        kill_if_running(proc)
    assert proc.returncode == 0, err
    summary = json.loads(sidecar_path(log).read_text())
    assert summary["complete"] is True, summary
    assert summary["lost"] == 0, summary
    assert summary["frames"] == n_bursts * per_burst
    with can.LogReader(str(log)) as reader:
        numbers = [int.from_bytes(m.data, "big") for m in reader]
    assert numbers == list(range(n_bursts * per_burst))


def test_record_in_a_thread_counts_what_it_could_not_keep(tmp_path: Path) -> None:
    spec = fresh_spec()
    log, ready = tmp_path / "drops.blf", tmp_path / "ready.json"
    stop = threading.Event()
    result: list[RecorderSummary] = []
    # a receive buffer of a few frames, and a sender far faster than the recorder
    worker = threading.Thread(
        target=lambda: result.append(
            record(spec, log, stop=stop, ready_file=ready, receive_buffer=256)
        )
    )
    worker.start()
    try:
        wait_for(ready.exists, 10.0, "the recorder's ready file")
        n = 5000
        with LoopbackBus(spec.channel) as bus:
            for i in range(n):
                bus.send(numbered(i))
            time.sleep(0.3)
            bus.send(numbered(n))  # after the burst, so that every gap is closed
            time.sleep(0.3)
    finally:
        stop.set()
        worker.join(10)
    summary = result[0]
    logged = read_log(log)
    assert summary.frames == len(logged)
    assert summary.kernel_drops is not None
    assert summary.kernel_drops > 0
    assert summary.frames + summary.kernel_drops == n + 1  # every frame kept or counted
    assert summary.sequence_gaps == summary.kernel_drops
    assert summary.lost == n + 1 - summary.frames
    assert summary.complete
    assert "NOT in this log" in summary.describe()


def test_record_rejects_bad_arguments(tmp_path: Path) -> None:
    spec = fresh_spec()
    with pytest.raises(ConfigError, match=r"format '\.csv' not supported"):
        record(spec, tmp_path / "frames.csv")
    with pytest.raises(ConfigError, match="does not exist"):
        record(spec, tmp_path / "missing" / "frames.blf")
    with pytest.raises(ConfigError, match="flush_interval"):
        record(spec, tmp_path / "frames.blf", flush_interval=0.0)


def test_python_can_player_replays_a_recorded_log(tmp_path: Path) -> None:
    spec, replay = fresh_spec(), fresh_spec()
    log, ready = tmp_path / "replay.blf", tmp_path / "ready.json"
    stop = threading.Event()
    worker = threading.Thread(
        target=record, args=(spec, log), kwargs={"stop": stop, "ready_file": ready}
    )
    worker.start()
    sent = sample_frames()
    try:
        wait_for(ready.exists, 10.0, "the recorder's ready file")
        with open_bus(spec) as bus:
            for msg in sent:
                bus.send(msg)
        time.sleep(0.2)
    finally:
        stop.set()
        worker.join(10)
    with open_bus(replay) as listener:
        subprocess.run(
            [
                *(sys.executable, "-m", "can.player", "--error-frames"),
                *("-i", "loopback", "-c", replay.channel, str(log)),
            ],
            check=True,
            capture_output=True,
            timeout=30,
        )
        played: list[can.Message] = []
        while (got := listener.recv(0.5)) is not None:
            played.append(got)
    assert [key(m) for m in played] == [key(m) for m in sent]


@pytest.mark.parametrize("msec", [0, 7, 45, 999])
def test_asc_log_reads_back_absolute_times_whatever_the_start_millisecond(
    tmp_path: Path, msec: int
) -> None:
    # python-can's own ASCWriter writes 12:00:00.045 as "12:00:00.45"; its reader then shifts
    # every frame by 0.405 s
    from hil.results.frames_log import open_writer as _open_writer

    start = float(int(time.time())) + msec / 1000 + 0.000321
    sent = [std(0x181 + i, bytes([i])) for i in range(3)]
    for i, msg in enumerate(sent):
        msg.timestamp = start + 0.01 * i
    log = tmp_path / "frames.asc"
    writer = _open_writer(log)
    for msg in sent:
        writer.on_message_received(msg)
    writer.stop()
    logged = read_log(log)
    assert [m.arbitration_id for m in logged] == [m.arbitration_id for m in sent]
    # the header keeps the start to the millisecond, frames are relative to it in microseconds
    for got, want in zip(logged, sent, strict=True):
        assert got.timestamp == pytest.approx(want.timestamp - 0.000321, abs=2e-6)
