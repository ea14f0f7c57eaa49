"""OFF (Object File Format, as Geomview and many mesh tools write it), read strictly: the
header's counts are checked against ``max_elements`` before anything is built and against
the body (a body cut short, or longer than announced, is an error), corner counts and
indices are whole numbers, vertex records may carry colours or normals after x y z
(COFF, NOFF, CNOFF), face records colours after their indices."""

from __future__ import annotations

import math
import re

import numpy as np

from ..domain.errors import ShapeError, TooLarge

_HEADER = re.compile(r"(ST)?(C)?(N)?OFF")
_INTEGER = re.compile(r"[0-9]+")
MAX_CORNERS = 1 << 16


def _fail(detail: str) -> ShapeError:
    return ShapeError("unreadable", f"could not read the OFF data: {detail}")


def _count(token: str, what: str) -> int:
    if not _INTEGER.fullmatch(token):
        raise _fail(f"the {what} count {token[:40]!r} is not a whole number")
    return int(token)


def read_off(data: bytes, max_elements: int | None = None):
    """(vertices (n, 3) float64, triangles (t, 3) int64: polygons fanned) of ASCII OFF."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # only comments can hold such bytes
    lines = (line.split("#", 1)[0].split() for line in text.splitlines())
    words = (w for w in lines if w)
    first = next(words, None)
    if first is None or not _HEADER.fullmatch(first[0]):
        raise _fail("it does not start with OFF (or COFF, NOFF, CNOFF, STOFF)")
    if len(first) > 1 and first[1].upper() == "BINARY":
        raise _fail("binary OFF is not read: save the mesh as ASCII OFF, PLY or OBJ")
    counts = first[1:] or next(words, [])
    if len(counts) < 2:
        raise _fail("the counts line (vertices faces [edges]) is missing")
    nv, nf = _count(counts[0], "vertex"), _count(counts[1], "face")
    if max_elements is not None and max(nv, nf) > max_elements:
        raise TooLarge(
            f"the OFF header announces {nv} vertices and {nf} faces, more than the limit of "
            f"{max_elements} (CURRENTS_MAX_ELEMENTS)"
        )
    vertices = np.empty((nv, 3))
    for k in range(nv):
        row = next(words, None)
        if row is None:
            raise _fail(
                f"the header announces {nv} vertices and {nf} faces, the body holds {k} vertices: the file is cut short"
            )
        if len(row) < 3:
            raise _fail(f"vertex {k} has {len(row)} coordinates, 3 are needed")
        try:
            vertices[k] = [float(w) for w in row[:3]]
        except ValueError:
            raise _fail(f"vertex {k}'s coordinates {' '.join(row[:3])[:80]!r} are not all numbers") from None
    triangles: list[tuple[int, int, int]] = []
    for k in range(nf):
        row = next(words, None)
        if row is None:
            raise _fail(
                f"the header announces {nv} vertices and {nf} faces, the body holds {nv} and {k}: the file is cut short"
            )
        corners = _corners(row[0], k)
        if len(row) < corners + 1:
            raise _fail(f"face {k} announces {corners} corners and lists {len(row) - 1}")
        idx = [_index(w, k) for w in row[1 : corners + 1]]
        triangles.extend((idx[0], idx[c], idx[c + 1]) for c in range(1, corners - 1))
    if next(words, None) is not None:
        raise _fail(f"the body holds more records than the header's {nv} vertices and {nf} faces")
    return vertices, np.array(triangles, np.int64).reshape(-1, 3)


def _corners(token: str, face: int) -> int:
    try:
        v = float(token)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v.is_integer() and 3 <= v <= MAX_CORNERS):
        raise _fail(f"face {face} has a corner count of {token[:40]!r}: a face has from 3 to {MAX_CORNERS} corners")
    return int(v)


def _index(token: str, face: int) -> int:
    if not _INTEGER.fullmatch(token):
        raise _fail(f"face {face} has the vertex index {token[:40]!r}, which is not a whole number of 0 or more")
    return int(token)
