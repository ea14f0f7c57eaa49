"""How the store writes what it keeps: arrays as .npy bytes, times as ISO 8601 UTC, and
which SQLite errors mean a full disk."""

from __future__ import annotations

import datetime as dt
import io
import sqlite3

import numpy as np


def _disk_full(exc: sqlite3.OperationalError) -> bool:
    text = str(exc)
    return "full" in text or "disk I/O" in text


def _blob(a: np.ndarray) -> memoryview:
    """The .npy bytes of ``a``, as a view of the buffer they were written to (no second copy:
    large shapes' arrays are tens of MiB)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getbuffer()


def _array(b: bytes) -> np.ndarray:
    return np.load(io.BytesIO(b), allow_pickle=False)


def _blob_of_arrays(arrays) -> memoryview:
    """A sequence of arrays (a self-term's gradient, one per metric term) as .npy records one
    after the other, their count first (a zip of them, .npz, took 10x longer to read)."""
    buf = io.BytesIO()
    np.save(buf, np.int64(len(arrays)), allow_pickle=False)
    for a in arrays:
        np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getbuffer()


def _arrays(b: bytes) -> tuple:
    f = io.BytesIO(b)
    return tuple(np.load(f, allow_pickle=False) for _ in range(int(np.load(f, allow_pickle=False))))


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds")
