"""The embedded store: SQLite (WAL) in the data directory.

Holds each shape's record and geometry, its discrete representations (points and
attributes of each, so that distances never re-parse or recompute them) and a cache of
self-terms <S,S> (with their vertex gradient once one was asked for) keyed by shape and
normalised metric. A shape and everything cached for it are written in one transaction
and deleted together (foreign keys with ON DELETE CASCADE).
"""
from __future__ import annotations

import datetime as dt
import io
import json
import sqlite3
import threading
from pathlib import Path

import numpy as np

from . import geometry
from .engine import SelfTerm
from .shapes import Shape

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
    result           BLOB
);
CREATE TABLE IF NOT EXISTS tiles (
    job_id       TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    tile         INTEGER NOT NULL,
    cross_terms  BLOB NOT NULL,
    PRIMARY KEY (job_id, tile)
);
CREATE TABLE IF NOT EXISTS self_terms (
    shape_id     TEXT NOT NULL REFERENCES shapes(id) ON DELETE CASCADE,
    metric       TEXT NOT NULL,
    energy       REAL NOT NULL,
    gradient     BLOB,
    PRIMARY KEY (shape_id, metric)
);
"""


def _blob(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _array(b: bytes) -> np.ndarray:
    return np.load(io.BytesIO(b), allow_pickle=False)


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds")


def shape_id(shape: Shape) -> str:
    """Content-derived id: the same geometry uploaded twice gets the same id."""
    return shape.content_hash()[:32]


def record(row: sqlite3.Row) -> dict:
    """The shape record of api.md."""
    return {
        "id": row["id"], "name": row["name"], "kind": row["kind"], "dim": row["dim"],
        "n_vertices": row["n_vertices"], "n_elements": row["n_elements"],
        "dropped_elements": row["dropped"], "created_at": row["created_at"],
    }


class Store:
    """SQLite store; safe to use from several threads (one connection per thread)."""

    def __init__(self, data_dir: Path | str):
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / "currents.sqlite3"
        self._local = threading.local()
        self._all: list[sqlite3.Connection] = []
        self._lock = threading.Lock()
        with self._conn() as c:
            c.executescript(SCHEMA)

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=30.0, check_same_thread=False)
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA synchronous=NORMAL")
            self._local.conn = conn
            with self._lock:
                self._all.append(conn)
        return conn

    def close(self) -> None:
        with self._lock:
            for conn in self._all:
                conn.close()
            self._all.clear()
        self._local = threading.local()

    # ------------------------------------------------------------ shapes

    def add_shape(self, shape: Shape) -> tuple[dict, bool]:
        """Store a shape with all its representations; (record, created). Nothing is
        written unless everything is."""
        sid = shape_id(shape)
        existing = self.get_record(sid)
        if existing is not None:
            return existing, False
        reps = {name: geometry.representation(shape, name) for name in geometry.names_for(shape)}
        now = _now()
        conn = self._conn()
        try:
            with conn:  # one transaction
                conn.execute(
                    "INSERT INTO shapes (id, name, kind, dim, input_dim, n_vertices, n_elements, dropped,"
                    " created_at, vertices, elements) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                    (sid, shape.name, shape.kind, shape.dim, shape.input_dim, shape.n_vertices,
                     shape.n_elements, shape.dropped, now, _blob(shape.vertices), _blob(shape.elements)),
                )
                conn.executemany(
                    "INSERT INTO representations (shape_id, name, points, attrs) VALUES (?,?,?,?)",
                    [(sid, name, _blob(el.points), _blob(el.attrs)) for name, el in reps.items()],
                )
        except sqlite3.IntegrityError:  # the same content raced in from another request
            return self.get_record(sid), False
        return self.get_record(sid), True

    def get_record(self, sid: str) -> dict | None:
        row = self._conn().execute("SELECT * FROM shapes WHERE id = ?", (sid,)).fetchone()
        return None if row is None else record(row)

    def list_records(self, limit: int = 100, cursor: int = 0) -> tuple[list[dict], int | None]:
        """Records in upload order after ``cursor``; (records, next cursor or None)."""
        rows = self._conn().execute("SELECT * FROM shapes WHERE seq > ? ORDER BY seq LIMIT ?",
                                    (cursor, limit + 1)).fetchall()
        nxt = rows[limit - 1]["seq"] if len(rows) > limit else None
        return [record(r) for r in rows[:limit]], nxt

    def load_shape(self, sid: str) -> Shape | None:
        """The shape with its stored representations attached (nothing recomputed)."""
        conn = self._conn()
        row = conn.execute("SELECT * FROM shapes WHERE id = ?", (sid,)).fetchone()
        if row is None:
            return None
        shape = Shape(vertices=_array(row["vertices"]), elements=_array(row["elements"]), kind=row["kind"],
                      input_dim=row["input_dim"], dropped=row["dropped"], name=row["name"])
        for rep in conn.execute("SELECT name, points, attrs FROM representations WHERE shape_id = ?", (sid,)):
            geometry.attach(shape, rep["name"], _array(rep["points"]), _array(rep["attrs"]))
        return shape

    def delete_shape(self, sid: str) -> bool:
        conn = self._conn()
        with conn:
            cur = conn.execute("DELETE FROM shapes WHERE id = ?", (sid,))
        return cur.rowcount > 0

    # ------------------------------------------------------------ self-terms

    def get_self_term(self, sid: str, metric_key: str) -> SelfTerm | None:
        row = self._conn().execute(
            "SELECT energy, gradient FROM self_terms WHERE shape_id = ? AND metric = ?", (sid, metric_key)
        ).fetchone()
        if row is None:
            return None
        return SelfTerm(row["energy"], None if row["gradient"] is None else _array(row["gradient"]))

    def get_self_terms(self, sids: list[str], metric_key: str) -> list[SelfTerm | None]:
        return [self.get_self_term(sid, metric_key) for sid in sids]

    def keep_self_terms(self, sids: list[str], metric_key: str, known: list, used) -> None:
        """Store the self-terms of ``used`` that are not the ``known`` (cached) objects."""
        for sid, old, new in zip(sids, known, used):
            if new is not old:
                self.put_self_term(sid, metric_key, new)

    def put_self_term(self, sid: str, metric_key: str, term: SelfTerm) -> None:
        """Keep a self-term; an entry with a gradient is never replaced by one without."""
        grad = None if term.gradient is None else _blob(term.gradient)
        conn = self._conn()
        try:
            with conn:
                conn.execute(
                    "INSERT INTO self_terms (shape_id, metric, energy, gradient) VALUES (?,?,?,?)"
                    " ON CONFLICT (shape_id, metric) DO UPDATE SET energy = excluded.energy,"
                    " gradient = COALESCE(excluded.gradient, self_terms.gradient)",
                    (sid, metric_key, term.energy, grad),
                )
        except sqlite3.IntegrityError:
            pass  # the shape was deleted meanwhile: nothing to cache

    def count_self_terms(self, sid: str | None = None) -> int:
        if sid is None:
            return self._conn().execute("SELECT COUNT(*) FROM self_terms").fetchone()[0]
        return self._conn().execute("SELECT COUNT(*) FROM self_terms WHERE shape_id = ?", (sid,)).fetchone()[0]

    # ------------------------------------------------------------ jobs

    def create_job(self, job_id: str, metric_key: str, rows: list[str], columns: list[str] | None,
                   total_pairs: int, tile_evaluations: int) -> None:
        now = _now()
        conn = self._conn()
        with conn:
            conn.execute(
                "INSERT INTO jobs (id, status, metric_key, rows, columns, total_pairs, tile_evaluations,"
                " created_at, updated_at) VALUES (?, 'queued', ?, ?, ?, ?, ?, ?, ?)",
                (job_id, metric_key, json.dumps(rows), None if columns is None else json.dumps(columns),
                 total_pairs, tile_evaluations, now, now),
            )

    def get_job(self, job_id: str) -> dict | None:
        row = self._conn().execute(
            "SELECT id, status, metric_key, rows, columns, total_pairs, done_pairs, tile_evaluations, error,"
            " created_at, updated_at, result IS NOT NULL AS has_result FROM jobs WHERE id = ?", (job_id,)
        ).fetchone()
        if row is None:
            return None
        job = dict(row)
        job["rows"] = json.loads(job["rows"])
        job["columns"] = None if job["columns"] is None else json.loads(job["columns"])
        return job

    def set_job_status(self, job_id: str, status: str) -> None:
        conn = self._conn()
        with conn:
            conn.execute("UPDATE jobs SET status = ?, updated_at = ? WHERE id = ? AND status IN ('queued', 'running')",
                         (status, _now(), job_id))

    def cancel_job(self, job_id: str) -> bool:
        """queued/running -> cancelled; False when the job had already ended."""
        conn = self._conn()
        with conn:
            cur = conn.execute("UPDATE jobs SET status = 'cancelled', updated_at = ? WHERE id = ?"
                               " AND status IN ('queued', 'running')", (_now(), job_id))
        return cur.rowcount > 0

    def finish_job(self, job_id: str, status: str, error: str | None = None) -> None:
        conn = self._conn()
        with conn:
            conn.execute("UPDATE jobs SET status = ?, error = ?, updated_at = ? WHERE id = ?"
                         " AND status IN ('queued', 'running')", (status, error, _now(), job_id))

    def put_tile(self, job_id: str, tile: int, cross_terms: np.ndarray, n_pairs: int) -> None:
        """Keep a finished tile and count its pairs done, in one transaction."""
        conn = self._conn()
        with conn:
            cur = conn.execute("INSERT OR IGNORE INTO tiles (job_id, tile, cross_terms) VALUES (?, ?, ?)",
                               (job_id, tile, _blob(cross_terms)))
            if cur.rowcount:
                conn.execute("UPDATE jobs SET done_pairs = done_pairs + ?, updated_at = ? WHERE id = ?",
                             (n_pairs, _now(), job_id))

    def job_tiles(self, job_id: str) -> dict[int, np.ndarray]:
        rows = self._conn().execute("SELECT tile, cross_terms FROM tiles WHERE job_id = ?", (job_id,))
        return {r["tile"]: _array(r["cross_terms"]) for r in rows}

    def put_result(self, job_id: str, squared_distances: np.ndarray) -> None:
        """Keep the matrix, mark the job succeeded and drop its tiles, in one transaction."""
        conn = self._conn()
        with conn:
            cur = conn.execute(
                "UPDATE jobs SET result = ?, status = 'succeeded', done_pairs = total_pairs, updated_at = ?"
                " WHERE id = ? AND status IN ('queued', 'running')", (_blob(squared_distances), _now(), job_id))
            if cur.rowcount:
                conn.execute("DELETE FROM tiles WHERE job_id = ?", (job_id,))

    def job_result(self, job_id: str) -> np.ndarray | None:
        row = self._conn().execute("SELECT result FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None or row["result"] is None else _array(row["result"])

    def unfinished_jobs(self) -> list[str]:
        rows = self._conn().execute(
            "SELECT id FROM jobs WHERE status IN ('queued', 'running') ORDER BY created_at").fetchall()
        return [r["id"] for r in rows]

    def shape_ids(self) -> list[str]:
        """Every stored shape's id, in upload order."""
        return [r["id"] for r in self._conn().execute("SELECT id FROM shapes ORDER BY seq")]

    def kinds(self) -> list[tuple[str, int]]:
        return [(r["kind"], r["dim"]) for r in self._conn().execute("SELECT DISTINCT kind, dim FROM shapes")]
