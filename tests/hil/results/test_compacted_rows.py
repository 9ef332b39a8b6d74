""":class:`hil.results.rundir.CompactedRows`: per-cycle records as arrays, whatever was compacted
when, read back the same; a reading thread beside the writing one sees every row once."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from hil.results.rundir import CompactedRows


@dataclass
class _Tail:
    t: list[float] = field(default_factory=list)
    x: list[np.ndarray] = field(default_factory=list)
    flag: list[bool] = field(default_factory=list)


def _rows() -> tuple[_Tail, CompactedRows]:
    tail = _Tail()

    def convert(a: int, b: int) -> dict[str, np.ndarray]:
        return {
            "t": np.array(tail.t[a:b], dtype=float),
            "x": np.array(tail.x[a:b], dtype=float).reshape(-1, 3),
            "flag": np.array(tail.flag[a:b], dtype=bool),
        }

    return tail, CompactedRows(tail, convert)


def _append(tail: _Tail, k: int) -> None:
    tail.t.append(k * 0.001)
    tail.x.append(np.array([k, -k, 2.0 * k]))
    tail.flag.append(k % 3 == 0)


def test_rows_read_back_the_same_across_compactions() -> None:
    tail, rows = _rows()
    assert len(rows) == 0
    assert rows.columns()["x"].shape == (0, 3)
    assert rows.compact() is None
    for k in range(1000):
        _append(tail, k)
        if k % 97 == 96:
            chunk = rows.compact()
            assert chunk is not None
            assert len(chunk["t"]) == 97
    assert len(rows) == 1000
    assert len(tail.t) == 1000 - 10 * 97  # the lists hold the tail alone
    c = rows.columns()
    assert np.array_equal(c["x"][:, 0], np.arange(1000.0))
    assert np.array_equal(c["t"], np.arange(1000) * 0.001)
    assert np.array_equal(c["flag"], np.arange(1000) % 3 == 0)
    for a, b in ((0, 0), (5, 96), (90, 200), (960, 1000), (970, 980), (0, 1000), (999, 1000)):
        part = rows.columns(a, b)
        assert np.array_equal(part["x"][:, 0], np.arange(a, b, dtype=float)), (a, b)
        assert part["x"].shape == (b - a, 3)


def test_a_reader_thread_sees_every_row_once() -> None:
    tail, rows = _rows()
    seen: list[np.ndarray] = []
    done = threading.Event()

    def read() -> None:
        sent = 0
        while True:
            finished = done.is_set()
            b = len(rows)
            if b > sent:
                seen.append(rows.columns(sent, b)["x"][:, 0])
                sent = b
            if finished:
                return

    reader = threading.Thread(target=read)
    reader.start()
    for k in range(20000):
        _append(tail, k)
        if k % 250 == 0:
            rows.compact()
    done.set()
    reader.join()
    assert np.array_equal(np.concatenate(seen), np.arange(20000.0))
