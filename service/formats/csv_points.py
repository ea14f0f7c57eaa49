"""CSV point sets: one point a row, ``x, y[, z][, w]``, read strictly.

A first row of names (``x, y, z, w``; ``weight`` for ``w``; any order) says which column is
which; without one, two columns are ``x, y``, three ``x, y, z`` and four ``x, y, z, w`` (a
weighted planar set needs the header: ``x, y, w``). Commas, semicolons or tabs separate the
fields; blank lines and lines starting with ``#`` are skipped. The weights default to 1.
"""

from __future__ import annotations

import re

import numpy as np

from ..domain.errors import ShapeError, TooLarge
from ..domain.shapes import Shape, from_points

_SPLIT = re.compile(r"\s*[,;\t]\s*")
_NAMES = {"x": "x", "y": "y", "z": "z", "w": "w", "weight": "w"}
_BY_WIDTH = {2: ("x", "y"), 3: ("x", "y", "z"), 4: ("x", "y", "z", "w")}


def _fail(detail: str) -> ShapeError:
    return ShapeError("unreadable", f"could not read the CSV data: {detail}")


def read_csv(data: bytes, name: str | None = None, max_elements: int | None = None) -> Shape:
    """A point set from CSV rows (see the module's docstring); TooLarge past
    ``max_elements`` rows, counted before any is parsed."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise _fail("it is not UTF-8 text") from None
    rows = [(k + 1, line.strip()) for k, line in enumerate(text.splitlines())]
    rows = [(k, line) for k, line in rows if line and not line.startswith("#")]
    if not rows:
        raise ShapeError("empty", "the CSV data holds no rows")
    if max_elements is not None and len(rows) > max_elements:
        raise TooLarge(
            f"the CSV data has {len(rows)} rows, more than the limit of {max_elements} (CURRENTS_MAX_ELEMENTS)"
        )
    first = _SPLIT.split(rows[0][1])
    if not _numeric(first[0]):
        columns = tuple(_column(word, rows[0][0]) for word in first)
        if len(set(columns)) < len(columns) or not {"x", "y"} <= set(columns):
            raise _fail(f"line {rows[0][0]}: the header must name x and y (and z, w) once each; got {rows[0][1]!r}")
        rows = rows[1:]
        if not rows:
            raise ShapeError("empty", "the CSV data holds a header and no points")
    elif len(first) in _BY_WIDTH:
        columns = _BY_WIDTH[len(first)]
    else:
        raise _fail(f"line {rows[0][0]} has {len(first)} fields: a point is x, y[, z][, w] (2 to 4 numbers)")
    values = np.empty((len(rows), len(columns)))
    for i, (line_no, line) in enumerate(rows):
        fields = _SPLIT.split(line)
        if len(fields) != len(columns):
            raise _fail(f"line {line_no} has {len(fields)} fields where the first point has {len(columns)}")
        try:
            values[i] = [float(f) for f in fields]
        except ValueError:
            raise _fail(f"line {line_no}: {line[:80]!r} holds a field that is not a number") from None
    at = {c: j for j, c in enumerate(columns)}
    coords = values[:, [at[c] for c in ("x", "y", "z") if c in at]]
    weights = values[:, at["w"]] if "w" in at else None
    return from_points(coords, weights, name=name)


def _numeric(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _column(word: str, line_no: int) -> str:
    key = word.strip().strip('"').lower()
    if key not in _NAMES:
        raise _fail(f"line {line_no}: unknown column {word!r} (the columns are x, y, z and w or weight)")
    return _NAMES[key]
