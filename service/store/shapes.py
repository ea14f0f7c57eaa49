"""Shapes in the store: content rows shared between owners, each owner's hold, labels and
upload time, and the discrete representations computed at upload (``ShapeRecords``)."""

from __future__ import annotations

import functools
import sqlite3
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from ..domain import geometry
from ..domain.errors import ShapeGone
from ..domain.geometry import Elements
from ..domain.shapes import Outline, Shape
from .codecs import _array, _blob, _now

T = TypeVar("T")


ID_LENGTH = 32  # hex digits of the content hash a shape's id keeps


def shape_id(shape: Shape) -> str:
    """Content-derived id: the same geometry uploaded twice gets the same id."""
    return shape.content_hash()[:ID_LENGTH]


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
        "diameter": row["diameter"],
        "created_at": created_at or row["created_at"],
    }


class ShapeRecords:
    """Shapes, their owners, labels and representations (mixed into ``Store``)."""

    def _conn(self) -> sqlite3.Connection:  # pragma: no cover - Store's
        raise NotImplementedError

    def _freeing(self, write: Callable[[], T]) -> T:  # pragma: no cover - Store's
        raise NotImplementedError

    def add_shape(self, shape: Shape, representations: dict[str, Elements], owner: str = "") -> tuple[dict, bool]:
        """Store a shape with its representations (``geometry.all_representations``, computed
        by the caller) for ``owner``; (record, created). Nothing is written unless
        everything is. The same geometry stored again (by anyone: it is computed once) only
        adds ``owner`` and its name to the shape's owners and labels."""
        sid = shape_id(shape)
        if self.exists(sid):
            new_owner = self._own(sid, owner, shape.name)
            return self._held(sid, owner), new_owner
        now = _now()
        conn = self._conn()
        try:
            with conn:  # one transaction
                conn.execute(
                    "INSERT INTO shapes (id, name, kind, dim, input_dim, n_vertices, n_elements, dropped,"
                    " diameter, created_at, vertices, elements, weights) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    (
                        sid,
                        None,
                        shape.kind,
                        shape.dim,
                        shape.input_dim,
                        shape.n_vertices,
                        shape.n_elements,
                        shape.dropped,
                        shape.diameter,
                        now,
                        _blob(shape.vertices),
                        _blob(shape.elements),
                        None if shape.weights is None else _blob(shape.weights),
                    ),
                )
                conn.execute(
                    "INSERT INTO shape_boxes (shape_id, box) VALUES (?, ?)",
                    (sid, np.ascontiguousarray(shape.box, "<f8").tobytes()),
                )
                for name, el in representations.items():  # one blob pair at a time: a large mesh's
                    conn.execute(  # representations are hundreds of MiB
                        "INSERT INTO representations (shape_id, name, points, attrs) VALUES (?,?,?,?)",
                        (sid, name, _blob(el.points), _blob(el.attrs)),
                    )
                self._own_in(conn, sid, owner, shape.name, now)
        except sqlite3.IntegrityError:  # the same content raced in from another request
            self._own(sid, owner, shape.name)
            return self._held(sid, owner), False
        return self._held(sid, owner), True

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

    def _held(self, sid: str, owner: str) -> dict[str, Any]:
        """The record of a shape ``owner`` was just given (a shape deleted in between: gone)."""
        rec = self.get_record(sid, owner)
        if rec is None:
            raise ShapeGone(f"shape {sid} was deleted while it was being stored: upload it again")
        return rec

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

    _RECORD_COLUMNS = "seq, id, name, kind, dim, input_dim, n_vertices, n_elements, dropped, diameter, created_at"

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

    def outlines(self, sids: list[str], load: Callable[[str], Shape]) -> dict[str, Outline]:
        """The ``Outline`` of each of ``sids`` that is stored (its geometry read by ``load``
        when asked for)."""
        conn = self._conn()
        out = {}
        for at in range(0, len(sids), 500):  # SQLite's bound on a statement's parameters
            chunk = sids[at : at + 500]
            marks = ",".join("?" * len(chunk))
            for row in conn.execute(
                "SELECT id, kind, dim, n_elements, box FROM shapes JOIN shape_boxes ON shape_id = id"
                f" WHERE id IN ({marks})",
                chunk,
            ):
                sid = row["id"]
                box = np.frombuffer(row["box"], "<f8").reshape(2, row["dim"])
                out[sid] = Outline(sid, row["kind"], row["dim"], row["n_elements"], box, functools.partial(load, sid))
        return {sid: out[sid] for sid in sids if sid in out}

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
            weights=None if row["weights"] is None else _array(row["weights"]),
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

    def shape_ids(self, owner: str | None = None) -> list[str]:
        """Every stored shape's id (``owner``'s), in upload order."""
        return [r["id"] for r in self.list_records(limit=10**9, owner=owner)[0]]

    def kinds(self, owner: str | None = None) -> list[tuple[str, int]]:
        """The (kind, dim) pairs of ``owner``'s (or every) stored shapes, sorted (read by one
        query: the server's start-up asks for them)."""
        sql, args = "SELECT DISTINCT kind, dim FROM shapes", []
        if owner is not None:
            sql, args = sql + " WHERE id IN (SELECT shape_id FROM shape_owners WHERE owner = ?)", [owner]
        return sorted((str(k), int(d)) for k, d in self._conn().execute(sql, args).fetchall())
