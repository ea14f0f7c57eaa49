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

from .compute.opencl import SUMS_VERSION
from .domain import geometry
from .domain.errors import CurrentsError
from .domain.geometry import Elements
from .domain.metrics import SelfTerm
from .domain.shapes import Shape
from .job_records import JobRecords
from .records import _array, _arrays, _blob, _blob_of_arrays, _disk_full, _now

SCHEMA = """
CREATE TABLE IF NOT EXISTS shapes (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    id           TEXT NOT NULL UNIQUE,
    name         TEXT,
    kind         TEXT NOT NULL,
    dim          INTEGER NOT NULL,
    input_dim    INTEGER NOT NULL,
    n_vertices   INTEGER NOT NULL,
    n_elements   INTEGER NOT NULL,
    dropped      INTEGER NOT NULL,
    created_at   TEXT NOT NULL,
    vertices     BLOB NOT NULL,
    elements     BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS representations (
    shape_id     TEXT NOT NULL REFERENCES shapes(id) ON DELETE CASCADE,
    name         TEXT NOT NULL,
    points       BLOB NOT NULL,
    attrs        BLOB NOT NULL,
    PRIMARY KEY (shape_id, name)
);
CREATE TABLE IF NOT EXISTS jobs (
    id               TEXT PRIMARY KEY,
    status           TEXT NOT NULL,
    metric_key       TEXT NOT NULL,
    rows             TEXT NOT NULL,
    columns          TEXT,
    total_pairs      INTEGER NOT NULL,
    done_pairs       INTEGER NOT NULL DEFAULT 0,
    tile_evaluations INTEGER NOT NULL,
    error            TEXT,
    created_at       TEXT NOT NULL,
    updated_at       TEXT NOT NULL,
    result           BLOB,
    run_started_at   REAL,
    run_start_pairs  INTEGER,
    kind             TEXT NOT NULL DEFAULT 'matrix',
    params           TEXT,
    progress         TEXT,
    owner            TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS tiles (
    job_id       TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    tile         INTEGER NOT NULL,
    cross_terms  BLOB NOT NULL,
    PRIMARY KEY (job_id, tile)
);
CREATE TABLE IF NOT EXISTS shape_owners (
    shape_id     TEXT NOT NULL REFERENCES shapes(id) ON DELETE CASCADE,
    owner        TEXT NOT NULL,
    created_at   TEXT,
    PRIMARY KEY (shape_id, owner)
);
CREATE TABLE IF NOT EXISTS shape_labels (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    shape_id     TEXT NOT NULL REFERENCES shapes(id) ON DELETE CASCADE,
    owner        TEXT NOT NULL,
    name         TEXT NOT NULL,
    UNIQUE (shape_id, owner, name)
);
CREATE TABLE IF NOT EXISTS self_terms (
    shape_id     TEXT NOT NULL REFERENCES shapes(id) ON DELETE CASCADE,
    metric       TEXT NOT NULL,
    energy       REAL NOT NULL,
    bound        REAL NOT NULL,
    gradient     BLOB,
    gradient_bound REAL NOT NULL DEFAULT 0,
    PRIMARY KEY (shape_id, metric)
);
CREATE TABLE IF NOT EXISTS meta (
    key          TEXT PRIMARY KEY,
    value        TEXT NOT NULL
);
"""


log = logging.getLogger(__name__)


def shape_id(shape: Shape) -> str:
    """Content-derived id: the same geometry uploaded twice gets the same id."""
    return shape.content_hash()[:32]


def record(row: sqlite3.Row, names: list[str], created_at: str | None = None) -> dict:
    """The shape record of api.md as one owner sees it: ``names`` every label that owner
    uploaded it under, in order, and ``created_at`` that owner's first upload (the content
    is shared between owners; its labels and times are not)."""
    return {
        "id": row["id"],
        "name": names[0] if names else None,
        "names": names,
        "kind": row["kind"],
        "dim": row["dim"],
        "input_dim": row["input_dim"],
        "n_vertices": row["n_vertices"],
        "n_elements": row["n_elements"],
        "dropped_elements": row["dropped"],
        "created_at": created_at or row["created_at"],
    }


class DirectoryInUse(CurrentsError):
    code, title = "directory-in-use", "Data directory in use"


class DirectoryUnusable(CurrentsError):
    code, title = "directory-unusable", "Data directory unusable"


def usable_directory(data_dir: Path) -> Path:
    """``data_dir``, made if missing and checked writable (a file created and removed in
    it); ``DirectoryUnusable`` naming the reason otherwise (read-only, not a folder, ...)."""
    import os
    import tempfile

    data_dir = Path(data_dir)
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=data_dir)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise DirectoryUnusable(
            f"the data directory {str(data_dir)!r} cannot be written: "
            f"{exc.strerror or type(exc).__name__} (CURRENTS_DATA_DIR)"
        ) from None
    return data_dir


def lock_directory(data_dir: Path):
    """Take the data directory's lock (an flock on ``server.lock``, holding our pid), or
    raise DirectoryInUse naming the pid that holds it."""
    import fcntl
    import os

    usable_directory(data_dir)
    fh = open(data_dir / "server.lock", "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        pid = fh.read().strip() or "unknown"
        fh.close()
        raise DirectoryInUse(
            f"the data directory {data_dir} is in use by another currents server (pid {pid}); "
            "one server per directory: scale out with Dask workers instead"
        ) from None
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()))
    fh.flush()
    return fh


class Store(JobRecords):
    """SQLite store; safe to use from several threads (one connection per thread). Shapes,
    their names and representations, and cached self-terms here; jobs, tiles and results in
    ``JobRecords``."""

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
            c.executescript(SCHEMA)
            self._migrate(c)
        self._reserve()

    @staticmethod
    def _migrate(c: sqlite3.Connection) -> None:
        """Bring a store written by an earlier version up to this schema (``SCHEMA`` is the
        whole of it: a new store needs none of these steps)."""
        have = {r["name"] for r in c.execute("PRAGMA table_info(jobs)")}
        for column, decl in (
            ("run_started_at", "REAL"),
            ("run_start_pairs", "INTEGER"),
            ("kind", "TEXT NOT NULL DEFAULT 'matrix'"),
            ("params", "TEXT"),
            ("progress", "TEXT"),
        ):
            if column not in have:
                c.execute(f"ALTER TABLE jobs ADD COLUMN {column} {decl}")
        # self-terms cached before they carried their error bounds: a cache, dropped
        if not {"bound", "gradient_bound"} <= {r["name"] for r in c.execute("PRAGMA table_info(self_terms)")}:
            c.execute("DROP TABLE self_terms")
            c.executescript(SCHEMA)
        if "owner" not in {r["name"] for r in c.execute("PRAGMA table_info(jobs)")}:
            c.execute("ALTER TABLE jobs ADD COLUMN owner TEXT NOT NULL DEFAULT ''")
        # labels kept by an earlier version (before owners), or a shape's one name before that
        if c.execute("SELECT name FROM sqlite_master WHERE name = 'shape_names'").fetchone():
            c.execute(
                "INSERT OR IGNORE INTO shape_labels (shape_id, owner, name) SELECT shape_id, '', name"
                " FROM shape_names ORDER BY seq"
            )
            c.execute("DROP TABLE shape_names")
        c.execute(
            "INSERT OR IGNORE INTO shape_labels (shape_id, owner, name) SELECT id, '', name FROM shapes"
            " WHERE name IS NOT NULL AND id NOT IN (SELECT shape_id FROM shape_labels) ORDER BY seq"
        )
        # shapes stored before owners: the one user's (the owner of a service without keys)
        c.execute(
            "INSERT OR IGNORE INTO shape_owners (shape_id, owner) SELECT id, '' FROM shapes"
            " WHERE id NOT IN (SELECT shape_id FROM shape_owners)"
        )
        # an owner's upload time, kept beside its hold since owners share content: the
        # holds of an earlier version get the shape's time (the first uploader's, as shown then)
        if "created_at" not in {r["name"] for r in c.execute("PRAGMA table_info(shape_owners)")}:
            c.execute("ALTER TABLE shape_owners ADD COLUMN created_at TEXT")
        c.execute(
            "UPDATE shape_owners SET created_at = (SELECT created_at FROM shapes WHERE id = shape_id)"
            " WHERE created_at IS NULL"
        )
        # a shape's content row names nobody: its labels are its owners' (copied above)
        c.execute("UPDATE shapes SET name = NULL WHERE name IS NOT NULL")
        # sums cached by a version whose sums have other bits (SUMS_VERSION): dropped, for every
        # path to give the same bits again (a running job's tiles are summed again)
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

    # ------------------------------------------------------------ shapes

    def add_shape(self, shape: Shape, representations: dict[str, Elements], owner: str = "") -> tuple[dict, bool]:
        """Store a shape with its representations (``geometry.all_representations``, computed
        by the caller) for ``owner``; (record, created). Nothing is written unless
        everything is. The same geometry stored again (by anyone: it is computed once) only
        adds ``owner`` and its name to the shape's owners and labels."""
        sid = shape_id(shape)
        if self.exists(sid):
            new_owner = self._own(sid, owner, shape.name)
            return self.get_record(sid, owner), new_owner
        now = _now()
        conn = self._conn()
        try:
            with conn:  # one transaction
                conn.execute(
                    "INSERT INTO shapes (id, name, kind, dim, input_dim, n_vertices, n_elements, dropped,"
                    " created_at, vertices, elements) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                    (
                        sid,
                        None,
                        shape.kind,
                        shape.dim,
                        shape.input_dim,
                        shape.n_vertices,
                        shape.n_elements,
                        shape.dropped,
                        now,
                        _blob(shape.vertices),
                        _blob(shape.elements),
                    ),
                )
                for name, el in representations.items():  # one blob pair at a time: a large mesh's
                    conn.execute(  # representations are hundreds of MiB
                        "INSERT INTO representations (shape_id, name, points, attrs) VALUES (?,?,?,?)",
                        (sid, name, _blob(el.points), _blob(el.attrs)),
                    )
                self._own_in(conn, sid, owner, shape.name, now)
        except sqlite3.IntegrityError:  # the same content raced in from another request
            self._own(sid, owner, shape.name)
            return self.get_record(sid, owner), False
        return self.get_record(sid, owner), True

    @staticmethod
    def _own_in(conn, sid: str, owner: str, name: str | None, now: str | None = None) -> bool:
        """Add ``owner`` (and its label) to a shape at ``now``; True when the owner is new."""
        cur = conn.execute(
            "INSERT OR IGNORE INTO shape_owners (shape_id, owner, created_at) VALUES (?, ?, ?)",
            (sid, owner, now or _now()),
        )
        if name is not None:
            conn.execute(
                "INSERT OR IGNORE INTO shape_labels (shape_id, owner, name) VALUES (?, ?, ?)", (sid, owner, name)
            )
        return cur.rowcount > 0

    def _own(self, sid: str, owner: str, name: str | None) -> bool:
        conn = self._conn()
        try:
            with conn:
                return self._own_in(conn, sid, owner, name)
        except sqlite3.IntegrityError:
            return False  # the shape was deleted meanwhile

    def add_name(self, sid: str, name: str | None, owner: str = "") -> None:
        """Add a label to a stored shape (kept once, in the order first given)."""
        self._own(sid, owner, name)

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

    def exists(self, sid: str) -> bool:
        return self._conn().execute("SELECT 1 FROM shapes WHERE id = ?", (sid,)).fetchone() is not None

    def owns(self, sid: str, owner: str | None) -> bool:
        """Whether ``owner`` may see shape ``sid`` (None: an administrator, who sees all)."""
        if owner is None:
            return self.exists(sid)
        q = "SELECT 1 FROM shape_owners WHERE shape_id = ? AND owner = ?"
        return self._conn().execute(q, (sid, owner)).fetchone() is not None

    def names(self, sids: list[str], owner: str | None = None) -> dict[str, list[str]]:
        """Every label of each of ``sids`` (``owner``'s, or everyone's), in the order given."""
        out: dict[str, list[str]] = {sid: [] for sid in sids}
        conn = self._conn()
        unique = list(out)
        for k in range(0, len(unique), 500):  # SQLite's limit on bound parameters
            chunk = unique[k : k + 500]
            marks = ",".join("?" * len(chunk))
            sql = f"SELECT shape_id, name FROM shape_labels WHERE shape_id IN ({marks})"
            args = list(chunk)
            if owner is not None:
                sql += " AND owner = ?"
                args.append(owner)
            for r in conn.execute(sql + " ORDER BY seq", args):
                if r["name"] not in out[r["shape_id"]]:
                    out[r["shape_id"]].append(r["name"])
        return out

    _RECORD_COLUMNS = "seq, id, name, kind, dim, input_dim, n_vertices, n_elements, dropped, created_at"

    def created(self, sids: list[str], owner: str | None) -> dict[str, str]:
        """When ``owner`` first uploaded each of ``sids`` (an administrator, None: nothing:
        the shapes' own times are shown)."""
        if owner is None:
            return {}
        out: dict[str, str] = {}
        for k in range(0, len(sids), 500):
            chunk = sids[k : k + 500]
            q = (
                f"SELECT shape_id, created_at FROM shape_owners WHERE owner = ? AND shape_id IN"
                f" ({','.join('?' * len(chunk))})"
            )
            out.update({r["shape_id"]: r["created_at"] for r in self._conn().execute(q, (owner, *chunk))})
        return out

    def get_record(self, sid: str, owner: str | None = None) -> dict | None:
        if not self.owns(sid, owner):
            return None
        row = self._conn().execute(f"SELECT {self._RECORD_COLUMNS} FROM shapes WHERE id = ?", (sid,)).fetchone()
        return None if row is None else record(row, self.names([sid], owner)[sid], self.created([sid], owner).get(sid))

    def label(self, sid: str, owner: str | None) -> str | None:
        """The first name ``owner`` gave shape ``sid`` (None: it gave none)."""
        names = self.names([sid], owner)[sid]
        return names[0] if names else None

    def list_records(
        self, limit: int = 100, cursor: int = 0, owner: str | None = None
    ) -> tuple[list[dict], int | None]:
        """``owner``'s (or every) records in upload order after ``cursor``; (records, next
        cursor or None)."""
        sql = f"SELECT {self._RECORD_COLUMNS} FROM shapes WHERE seq > ?"
        args: list = [cursor]
        if owner is not None:
            sql += " AND id IN (SELECT shape_id FROM shape_owners WHERE owner = ?)"
            args.append(owner)
        rows = self._conn().execute(sql + " ORDER BY seq LIMIT ?", (*args, limit + 1)).fetchall()
        nxt = rows[limit - 1]["seq"] if len(rows) > limit else None
        rows = rows[:limit]
        ids = [r["id"] for r in rows]
        names, created = self.names(ids, owner), self.created(ids, owner)
        return [record(r, names[r["id"]], created.get(r["id"])) for r in rows], nxt

    def load_shape(self, sid: str) -> Shape | None:
        """The shape with its stored representations attached (nothing recomputed)."""
        conn = self._conn()
        row = conn.execute("SELECT * FROM shapes WHERE id = ?", (sid,)).fetchone()
        if row is None:
            return None
        shape = Shape(
            vertices=_array(row["vertices"]),
            elements=_array(row["elements"]),
            kind=row["kind"],
            input_dim=row["input_dim"],
            dropped=row["dropped"],
        )  # no name: a name is an owner's label (``label``), the content is everyone's
        for rep in conn.execute("SELECT name, points, attrs FROM representations WHERE shape_id = ?", (sid,)):
            geometry.attach(shape, rep["name"], _array(rep["points"]), _array(rep["attrs"]))
        return shape

    def delete_shape(self, sid: str, owner: str | None = None) -> bool:
        """``owner``'s hold on the shape removed, the shape itself (and all cached for it)
        once nobody holds it; an administrator (None) removes it for everyone. Works on a
        full disk too (``_freeing``)."""
        return self._freeing(lambda: self._delete_shape(sid, owner))

    def _delete_shape(self, sid: str, owner: str | None) -> bool:
        conn = self._conn()
        with conn:
            if owner is not None:
                cur = conn.execute("DELETE FROM shape_owners WHERE shape_id = ? AND owner = ?", (sid, owner))
                if not cur.rowcount:
                    return False
                conn.execute("DELETE FROM shape_labels WHERE shape_id = ? AND owner = ?", (sid, owner))
                if conn.execute("SELECT 1 FROM shape_owners WHERE shape_id = ?", (sid,)).fetchone():
                    return True
            cur = conn.execute("DELETE FROM shapes WHERE id = ?", (sid,))
        return cur.rowcount > 0 or owner is not None

    # ------------------------------------------------------------ self-terms

    def get_self_term(self, sid: str, key: str, gradient: bool = True) -> SelfTerm | None:
        """The cached <S,S> of a shape under ``key``, with its gradient if one is kept and
        ``gradient`` asks for it (read only then: a large shape's is megabytes)."""
        row = (
            self._conn()
            .execute(
                f"SELECT energy, bound, {'gradient' if gradient else 'NULL AS gradient'}, gradient_bound"
                " FROM self_terms WHERE shape_id = ? AND metric = ?",
                (sid, key),
            )
            .fetchone()
        )
        if row is None:
            return None
        grads = None if row["gradient"] is None else _arrays(row["gradient"])
        return SelfTerm(row["energy"], None, row["bound"], row["gradient_bound"], element_gradients=grads)

    def get_self_terms(self, sids: list[str], keys: list[str], gradients=None) -> list[SelfTerm | None]:
        """The cached <S,S> of each shape under its key (``metrics.self_term_key``), with its
        gradient where ``gradients`` (one bool a shape; default: all) asks for it."""
        gradients = [True] * len(sids) if gradients is None else gradients
        return [self.get_self_term(sid, key, g) for sid, key, g in zip(sids, keys, gradients)]

    def keep_self_terms(self, sids: list[str], keys: list[str], known: list, used) -> None:
        """Store the self-terms of ``used`` that are not the ``known`` (cached) objects."""
        for sid, key, old, new in zip(sids, keys, known, used):
            if new is not old:
                self.put_self_term(sid, key, new)

    def put_self_term(self, sid: str, metric_key: str, term: SelfTerm) -> None:
        """Keep a self-term. A stored value is never replaced (every path computes the same
        bits, see ``compute.opencl``); a gradient computed later is added to it, with its bound."""
        grad = None if term.element_gradients is None else _blob_of_arrays(term.element_gradients)
        conn = self._conn()
        try:
            with conn:
                conn.execute(
                    "INSERT INTO self_terms (shape_id, metric, energy, bound, gradient, gradient_bound)"
                    " VALUES (?,?,?,?,?,?) ON CONFLICT (shape_id, metric) DO UPDATE SET"
                    " gradient_bound = CASE WHEN self_terms.gradient IS NULL THEN excluded.gradient_bound"
                    " ELSE self_terms.gradient_bound END,"
                    " gradient = COALESCE(self_terms.gradient, excluded.gradient)",
                    (sid, metric_key, term.energy, term.bound, grad, term.gradient_bound),
                )
        except sqlite3.IntegrityError:
            pass  # the shape was deleted meanwhile: nothing to cache
        except sqlite3.OperationalError as exc:
            if not _disk_full(exc):
                raise
            log.warning("the disk is full: a self-term was computed but not cached")

    def count_self_terms(self, sid: str | None = None) -> int:
        if sid is None:
            return self._conn().execute("SELECT COUNT(*) FROM self_terms").fetchone()[0]
        return self._conn().execute("SELECT COUNT(*) FROM self_terms WHERE shape_id = ?", (sid,)).fetchone()[0]

    def shape_ids(self, owner: str | None = None) -> list[str]:
        """Every stored shape's id (``owner``'s), in upload order."""
        return [r["id"] for r in self.list_records(limit=10**9, owner=owner)[0]]

    def kinds(self, owner: str | None = None) -> list[tuple[str, int]]:
        return sorted({(r["kind"], r["dim"]) for r in self.list_records(limit=10**9, owner=owner)[0]})
