""":class:`hil.results.background_writes.BackgroundWriter` and the rows written through it
(:class:`hil.results.rundir.RowsWriter`): a write that blocks in the kernel (a FIFO nobody reads
yet) holds up nobody who hands writes over; the writes land in order; a full disk (a real small
tmpfs, ``small_disk``) is raised in the handing thread, at the next hand-over or at the close."""

from __future__ import annotations

import errno
import os
import threading
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from hil.results.background_writes import BackgroundWriter, write_bytes_atomic
from hil.results.rundir import RowsWriter, load_rows, save_records


def _append_text(path: Path, text: str) -> None:
    with path.open("a") as f:
        f.write(text)


def test_a_blocked_write_holds_up_no_hand_over(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    log = tmp_path / "log"
    got: list[str] = []

    def read_late() -> None:  # a reader 1 s from now: until then the FIFO's writer blocks
        time.sleep(1.0)
        got.append(fifo.read_text())

    reader = threading.Thread(target=read_late)
    reader.start()
    writes = BackgroundWriter("test")
    # the first write opens the FIFO for writing: the kernel blocks it until the reader opens it
    t0 = time.monotonic()
    writes.submit(partial(fifo.write_text, "through the fifo\n"))
    for k in range(100):
        writes.submit(partial(_append_text, log, f"{k}\n"))
    handed_over_s = time.monotonic() - t0
    written_meanwhile = log.exists()
    writes.close()  # waits for all of them
    reader.join(5)
    assert handed_over_s < 0.5  # 101 hand-overs while the thread was blocked
    assert not written_meanwhile  # every later write waits behind the blocked one, in order
    assert got == ["through the fifo\n"]
    assert log.read_text().split() == [str(k) for k in range(100)]


def test_a_full_disk_is_raised_at_the_next_hand_over(small_disk: Path) -> None:
    writes = BackgroundWriter("test")
    big = bytes(192 * 1024)  # twice the disk
    writes.submit(partial(write_bytes_atomic, small_disk / "big", big))
    deadline = time.monotonic() + 10
    with pytest.raises(OSError, match="No space") as raised:  # noqa: PT012 (a hand-over later)
        while time.monotonic() < deadline:
            writes.submit(partial(_append_text, small_disk / "after", "x"))
            time.sleep(0.01)
    assert raised.value.errno == errno.ENOSPC
    with pytest.raises(OSError, match="No space left on device"):
        writes.close()
    assert not (small_disk / "big").exists()  # the rename never came: no file cut short


def test_rows_land_in_order_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / "control.rows"
    rows = RowsWriter(path)
    for b in range(5):
        t = np.arange(b * 10, b * 10 + 10) * 1e-3
        rows.append({"t": t, "x": np.stack([t, -t], axis=1)})
    rows.close()
    back = load_rows(path)
    assert back is not None
    np.testing.assert_array_equal(back["t"], np.arange(50) * 1e-3)
    np.testing.assert_array_equal(back["x"][:, 1], -np.arange(50) * 1e-3)


def test_rows_on_a_full_disk_fail_at_the_close(small_disk: Path) -> None:
    rows = RowsWriter(small_disk / "truth.rows")
    rows.append({"t": np.zeros(192 * 1024 // 8)})  # 192 KiB of rows: twice the disk
    with pytest.raises(OSError, match="No space") as raised:
        rows.close()
    assert raised.value.errno == errno.ENOSPC
    # removed once the complete records are elsewhere: the failed write does not matter then
    rows = RowsWriter(small_disk / "again.rows")
    rows.append({"t": np.zeros(192 * 1024 // 8)})
    rows.close(remove=True)
    assert not (small_disk / "again.rows").exists()


def test_any_error_of_a_write_is_raised_not_lost(tmp_path: Path) -> None:
    """Not only an OSError: a write that raises anything ends the writing, and the handing
    thread gets the error (a writer thread that died silently would drop every later write)."""
    writes = BackgroundWriter("test")

    def broken() -> None:
        raise ValueError("I/O operation on closed file")

    writes.submit(broken)
    writes.submit(partial(_append_text, tmp_path / "after", "x"))
    with pytest.raises(ValueError, match="closed file"):
        writes.close()
    assert not (tmp_path / "after").exists()  # dropped after the failed write


def test_rows_removed_after_a_failed_small_batch(tmp_path: Path) -> None:
    """A batch smaller than the file's buffer that fails (``/dev/full``: ENOSPC at the flush)
    stays in the buffer; ``close(remove=True)`` (the complete records are elsewhere) must still
    remove the rows, not raise at the buffer's second flush."""
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full here")
    path = tmp_path / "control.rows"
    path.symlink_to("/dev/full")
    rows = RowsWriter(path)
    rows.append({"t": np.zeros(8)})  # 64 bytes of rows, and the header
    rows.close(remove=True)
    assert not path.is_symlink()


def test_rows_stay_complete_when_the_npz_does_not_fit(small_disk: Path) -> None:
    """:func:`save_records` on a full disk: no ``.npz`` cut short, and the rows file holds every
    batch handed over before it (they are waited for before the error is raised)."""
    rows = RowsWriter(small_disk / "truth.rows")
    for b in range(4):
        rows.append({"t": np.arange(b * 100, b * 100 + 100, dtype=float)})
    with pytest.raises(OSError, match="No space"):
        save_records(small_disk / "truth.npz", rows, t=np.random.default_rng(0).random(40_000))
    assert not (small_disk / "truth.npz").exists()
    back = load_rows(small_disk / "truth.rows")
    assert back is not None
    np.testing.assert_array_equal(back["t"], np.arange(400, dtype=float))
