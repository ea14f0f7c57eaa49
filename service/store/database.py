"""The embedded store: SQLite (WAL) in the data directory.

Holds each shape's record and geometry, its discrete representations (points and
attributes of each, so that distances never re-parse or recompute them) and a cache of
self-terms <S,S> (with their gradient on the elements once one was asked for) keyed by shape and
normalised metric. A shape and everything cached for it are written in one transaction
and deleted together (foreign keys with ON DELETE CASCADE).
"""

from __future__ import annotations

import logging
import shutil
import sqlite3
import threading
from pathlib import Path

from ..compute.device import SUMS_VERSION
from .codecs import _disk_full
from .directory import lock_directory, usable_directory
from .jobs import JobRecords
from .schema import create_or_migrate
from .self_terms import SelfTermRecords
from .shapes import ShapeRecords
from .spectra import SpectrumRecords

log = logging.getLogger(__name__)


class Store(ShapeRecords, SelfTermRecords, SpectrumRecords, JobRecords):
    """SQLite store; safe to use from several threads (one connection per thread). Shapes,
    their names and representations in ``ShapeRecords``, cached self-terms in
    ``SelfTermRecords``, cached spectra in ``SpectrumRecords``, jobs, tiles and results in
    ``JobRecords``; the tables in ``schema``."""

    def __init__(self, data_dir: Path | str, exclusive: bool = False, timeout: float = 30.0):
        """``exclusive``: this process is the directory's one server (``DirectoryInUse``
        when another holds it; the lock dies with its process, a killed one included)."""
        self.data_dir = usable_directory(Path(data_dir))
        self._lockfile = lock_directory(self.data_dir) if exclusive else None
        self.timeout = timeout  # seconds a write waits for another writer's lock
        self.path = self.data_dir / "currents.sqlite3"
        self._local = threading.local()
        self._all: list[sqlite3.Connection] = []
        self._lock = threading.Lock()
        with self._conn() as c:
            create_or_migrate(c)
            self._drop_other_sums(c)
        self._reserve()

    @staticmethod
    def _drop_other_sums(c: sqlite3.Connection) -> None:
        """Sums cached by a version whose sums have other bits (``SUMS_VERSION``) dropped,
        for every path to give the same bits again (a running job's tiles are summed again)."""
        stamp = c.execute("SELECT value FROM meta WHERE key = 'sums'").fetchone()
        if stamp is None or stamp["value"] != SUMS_VERSION:
            c.execute("DELETE FROM self_terms")
            c.execute("DELETE FROM tiles")
            c.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('sums', ?)", (SUMS_VERSION,))

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=self.timeout, check_same_thread=False)
            conn.row_factory = sqlite3.Row
            # a new store gives freed pages back to the disk (``_freeing``); an older one keeps
            # them for its later writes (switching needs a VACUUM, twice its size on disk)
            conn.execute("PRAGMA auto_vacuum=INCREMENTAL")
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA synchronous=NORMAL")
            # freed pages are not zeroed through the log (a build's default may be ON): a
            # delete then writes a few pages, not the size of what it frees, and runs on a full disk
            conn.execute("PRAGMA secure_delete=FAST")
            self._local.conn = conn
            with self._lock:
                self._all.append(conn)
        return conn

    def close(self) -> None:
        if self._lockfile is not None:
            self._lockfile.close()  # releases the directory
            self._lockfile = None
        with self._lock:
            for conn in self._all:
                conn.close()
            self._all.clear()
        self._local = threading.local()

    def size_mb(self) -> float:
        """What the store holds, MiB: the database's pages in use, as its latest commit
        sees them (those still in the write-ahead log included; pages freed by deletes are
        not counted: later writes reuse them). Shapes, cached sums, jobs, tiles and results
        alike: this is what the quota counts."""
        c = self._conn()
        pages = c.execute("PRAGMA page_count").fetchone()[0] - c.execute("PRAGMA freelist_count").fetchone()[0]
        return pages * c.execute("PRAGMA page_size").fetchone()[0] / 2**20

    # a file of this many bytes kept beside the database and given up when the disk is full,
    # so that a delete (which writes to the log before it frees anything) can still run
    RESERVE_BYTES = 8 * 2**20

    def _reserve(self) -> None:
        """Keep the reserve file (quietly not, on a disk that has no room for it)."""
        path = self.data_dir / "reserve.bin"
        if path.exists() and path.stat().st_size == self.RESERVE_BYTES:
            return
        try:
            with open(path, "wb") as fh:
                fh.write(bytes(self.RESERVE_BYTES))  # written, not sparse: the blocks are taken
        except OSError:
            path.unlink(missing_ok=True)

    def _freeing(self, write):
        """Run a write that frees space (a delete); on a full disk, give up the reserve file
        and run it again. When the disk is short of room, then give the freed pages back to
        it and take the reserve back (otherwise later writes reuse them, and a delete costs
        no checkpoint, which could wait for readers)."""
        reserve = self.data_dir / "reserve.bin"
        try:
            out = write()
        except sqlite3.OperationalError as exc:
            if not _disk_full(exc):
                raise
            reserve.unlink(missing_ok=True)
            out = write()
        if reserve.exists() and shutil.disk_usage(self.data_dir).free >= 4 * self.RESERVE_BYTES:
            return out
        conn = self._conn()
        try:
            # the log into the database (which may have to grow for it: on a full disk, with
            # the reserve's room), then the freed pages off the end of the file
            if conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0] and reserve.exists():
                reserve.unlink()
                conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
            # a few hundred pages at a time, each moved through the log before the file shrinks
            while conn.execute("PRAGMA freelist_count").fetchone()[0]:
                conn.execute("PRAGMA incremental_vacuum(256)").fetchall()
                if conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()[0]:
                    break  # a reader holds the log: the rest at the next delete
        except sqlite3.OperationalError as exc:
            log.warning("after a delete, the store could not give its space back yet: %s", exc)
        self._reserve()
        return out
