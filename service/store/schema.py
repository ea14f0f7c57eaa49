"""The store's tables, complete, and the migrations that bring an older store to them.

``SCHEMA`` is the whole schema: a new store is made from it alone and stamped with the
latest version (``PRAGMA user_version``). ``MIGRATIONS[v]`` brings a store of version ``v``
to ``v + 1``; stores written before versions were kept are version 0, whatever their age,
so the first migration inspects the tables instead of trusting a number.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Callable

import numpy as np

from ..domain.shapes import box_of, diameter_of
from .codecs import _array
from .directory import DirectoryUnusable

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
    diameter     REAL NOT NULL DEFAULT 0,
    created_at   TEXT NOT NULL,
    vertices     BLOB NOT NULL,
    elements     BLOB NOT NULL,
    weights      BLOB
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
    owner            TEXT NOT NULL DEFAULT '',
    checkpoint       TEXT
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
CREATE TABLE IF NOT EXISTS shape_boxes (
    shape_id     TEXT PRIMARY KEY REFERENCES shapes(id) ON DELETE CASCADE,
    box          BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS spectra (
    shape_id     TEXT NOT NULL REFERENCES shapes(id) ON DELETE CASCADE,
    metric       TEXT NOT NULL,
    grid         TEXT NOT NULL,
    step         INTEGER NOT NULL,
    vector       BLOB NOT NULL,
    mass         REAL NOT NULL,
    norm         REAL NOT NULL,
    weighted     REAL NOT NULL,
    energy       REAL NOT NULL,
    PRIMARY KEY (shape_id, metric)
);
CREATE TABLE IF NOT EXISTS meta (
    key          TEXT PRIMARY KEY,
    value        TEXT NOT NULL
);
"""


def _catch_up_unversioned(c: sqlite3.Connection) -> None:
    """Version 0 -> 1: a store of any version before migrations were numbered, brought to
    ``SCHEMA`` by looking at what it has (each step does nothing where it is not needed)."""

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


def _bind_job_metrics(c: sqlite3.Connection) -> None:
    """Version 1 -> 2: every job keeps its metric's binding (``params.bound``: the kind of its
    shapes and the dimension they are compared in, the largest of theirs), as jobs are now
    submitted. A job whose shapes are gone keeps none (it fails, as it would have, when run)."""
    for row in c.execute("SELECT id, rows, columns, params FROM jobs").fetchall():
        params = json.loads(row[3]) if row[3] else {}
        if "bound" in params:
            continue
        ids = list(dict.fromkeys(json.loads(row[1]) + (json.loads(row[2]) if row[2] else [])))
        shapes = [c.execute("SELECT kind, dim FROM shapes WHERE id = ?", (sid,)).fetchone() for sid in ids]
        if not ids or None in shapes:
            continue
        params["bound"] = {"kind": shapes[0][0], "dim": max(int(s[1]) for s in shapes)}
        c.execute("UPDATE jobs SET params = ? WHERE id = ?", (json.dumps(params), row[0]))


def _job_checkpoints(c: sqlite3.Connection) -> None:
    """Version 2 -> 3: a registration keeps where it stands (``checkpoint``, JSON) to resume
    from after a restart."""
    if "checkpoint" not in {r[1] for r in c.execute("PRAGMA table_info(jobs)")}:
        c.execute("ALTER TABLE jobs ADD COLUMN checkpoint TEXT")


def _shape_diameters(c: sqlite3.Connection) -> None:
    """Version 3 -> 4: every shape states its diameter (its bounding box's diagonal), read
    from its stored vertices."""
    if "diameter" not in {r[1] for r in c.execute("PRAGMA table_info(shapes)")}:
        c.execute("ALTER TABLE shapes ADD COLUMN diameter REAL NOT NULL DEFAULT 0")
    for sid, blob in c.execute("SELECT id, vertices FROM shapes").fetchall():
        c.execute("UPDATE shapes SET diameter = ? WHERE id = ?", (diameter_of(_array(blob)), sid))


def _point_weights(c: sqlite3.Connection) -> None:
    """Version 4 -> 5: a point set keeps its weights (``weights``, .npy; NULL for surfaces
    and curves, which every earlier shape is)."""
    if "weights" not in {r[1] for r in c.execute("PRAGMA table_info(shapes)")}:
        c.execute("ALTER TABLE shapes ADD COLUMN weights BLOB")


def _spectra(c: sqlite3.Connection) -> None:
    """Version 5 -> 6: the spectral path's coefficients kept per shape and metric
    (``spectra``: one grid's at a time; ``SCHEMA`` has made the table, empty), and every
    shape's box (``shape_boxes``, (2, dim) little-endian float64: its vertices' lowest and
    highest coordinates, read from its stored vertices), which a matrix's grid is made from
    without reading the geometry (a table of its own: a column after the shapes' blobs is
    read through their overflow pages)."""
    for sid, blob in c.execute(
        "SELECT id, vertices FROM shapes WHERE id NOT IN (SELECT shape_id FROM shape_boxes)"
    ).fetchall():
        box = np.ascontiguousarray(box_of(_array(blob)), "<f8").tobytes()
        c.execute("INSERT INTO shape_boxes (shape_id, box) VALUES (?, ?)", (sid, box))


MIGRATIONS: tuple[Callable[[sqlite3.Connection], None], ...] = (
    _catch_up_unversioned,
    _bind_job_metrics,
    _job_checkpoints,
    _shape_diameters,
    _point_weights,
    _spectra,
)
VERSION = len(MIGRATIONS)


def create_or_migrate(c: sqlite3.Connection) -> None:
    """Make the schema in an empty database, or migrate an older one to ``VERSION`` (the
    tables it lacks created first: a migration may read them)."""
    fresh = c.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'shapes'").fetchone() is None
    c.executescript(SCHEMA)
    version = VERSION if fresh else c.execute("PRAGMA user_version").fetchone()[0]
    if version > VERSION:
        raise DirectoryUnusable(
            f"the store in the data directory is of version {version}, newer than this service's"
            f" {VERSION}: run a newer currents-service on it (CURRENTS_DATA_DIR)"
        )
    for step in MIGRATIONS[version:]:
        step(c)
    c.execute(f"PRAGMA user_version = {VERSION}")
