"""How the store writes what it keeps: arrays as .npy bytes, times as ISO 8601 UTC, and
which SQLite errors mean a full disk."""

from __future__ import annotations

import datetime as dt
import io
import logging
import sqlite3

import numpy as np

log = logging.getLogger(__name__)


def _disk_full(exc: sqlite3.OperationalError) -> bool:
    text = str(exc)
    return "full" in text or "disk I/O" in text


def _keep_cached(conn: sqlite3.Connection, statement: str, params: tuple, what: str) -> None:
    """Write one row of a cache (``what``, for the log) in its own transaction: nothing when
    its shape was deleted meanwhile, a warning instead of an error on a full disk (what was
    computed is answered all the same)."""
    try:
        with conn:
            conn.execute(statement, params)
    except sqlite3.IntegrityError:
        pass  # the shape was deleted meanwhile: nothing to cache
    except sqlite3.OperationalError as exc:
        if not _disk_full(exc):
            raise
        log.warning("the disk is full: %s was computed but not cached", what)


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
