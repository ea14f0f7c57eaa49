"""PLY (Stanford polygon files): a reader that maps the file instead of building objects.

A binary PLY whose vertex records are fixed-size and whose faces all have the same number
of corners (what scanners and mesh tools write) is read as numpy views on the bytes: the
memory it costs is the file plus the float64 vertices and int64 faces; faces of several
sizes are read record by record. ASCII bodies are parsed by numpy in one pass. Anything
else (ASCII faces of several sizes, list properties on other elements) returns None, and
the caller falls back to a general parser. Polygons are fanned into triangles.

The header's counts are checked against ``max_elements`` before anything is allocated, and
against the body: a body cut short is an error, never a smaller mesh.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

import numpy as np

from ..domain.errors import ShapeError, TooLarge

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_FORMATS: dict[str, str] = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_FACE_LISTS = ("vertex_indices", "vertex_index")
_HEADER_LIMIT = 1 << 20  # bytes of header searched for end_header


MAX_CORNERS = 1 << 16  # corners of one polygon: more is a lying count, not a face


def _fail(detail: str) -> ShapeError:
    return ShapeError("unreadable", f"could not read the PLY data: {detail}")


def _corner_count(value, face: int) -> int:
    """A face's corner count as read (a number of the body), checked: an integer from 3 to
    ``MAX_CORNERS`` (a count of -1 would read the rest of the file, 10^9 allocate it)."""
    v = float(value)
    if not (math.isfinite(v) and v.is_integer() and 3 <= v <= MAX_CORNERS):
        raise _fail(f"face {face} has a corner count of {v:.10g}: a face has from 3 to {MAX_CORNERS} corners")
    return int(v)


def _cut_short(elements, element, held: int) -> ShapeError:
    """The body ends within ``element``, after ``held`` of its records."""
    count = {e.name: e.count for e in elements}
    got = {"vertex": count.get("vertex", 0), "face": count.get("face", 0)}
    got[element.name] = held
    if element.name == "vertex":
        got["face"] = 0
    return _fail(
        f"the header announces {count.get('vertex')} vertices and {count.get('face', 0)} faces, the body "
        f"holds {got['vertex']} and {got['face']}: the file is cut short"
    )


class _Element:
    def __init__(self, name: str, count: int):
        self.name, self.count = name, count
        self.props: list[tuple[str, str, str | None]] = []  # (name, type, list count type or None)

    @property
    def fixed(self) -> bool:
        return all(lt is None for _, _, lt in self.props)


def _header(data: bytes) -> tuple[str, list[_Element], int]:
    """(format, elements, offset of the body)."""
    if not data.startswith(b"ply"):
        raise _fail("it does not start with 'ply'")
    m = re.search(rb"end_header[ \t]*\r?\n", data[:_HEADER_LIMIT])
    if m is None:
        raise _fail("no 'end_header' line in its first MiB")
    fmt, elements = None, []
    for lineno, raw in enumerate(data[: m.start()].split(b"\n")[1:], start=2):
        words = raw.decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) == 3 and words[1] in _FORMATS:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append(_Element(words[1], int(words[2])))
        elif words[0] == "property" and elements and len(words) == 3 and words[1] in _TYPES:
            elements[-1].props.append((words[2], _TYPES[words[1]], None))
        elif (
            words[0] == "property"
            and elements
            and len(words) == 5
            and words[1] == "list"
            and words[2] in _TYPES
            and words[3] in _TYPES
        ):
            elements[-1].props.append((words[4], _TYPES[words[3]], _TYPES[words[2]]))
        else:
            raise _fail(f"header line {lineno} is not a PLY header line: {raw[:80]!r}")
    if fmt is None:
        raise _fail("the header has no 'format ascii|binary_little_endian|binary_big_endian 1.0' line")
    return fmt, elements, m.end()


def _check_counts(elements: list[_Element], max_elements: int | None) -> None:
    if max_elements is None:
        return
    for e in elements:
        if e.name in ("vertex", "face", "edge") and e.count > max_elements:
            raise TooLarge(
                f"the PLY header announces {e.count} {e.name} records, more than the limit of "
                f"{max_elements} (CURRENTS_MAX_ELEMENTS)"
            )


def _coordinates(names: list[str], columns: Callable[[str], Any]) -> np.ndarray:
    """(n, 2 or 3) float64 from the x, y (and z) columns."""
    if "x" not in names or "y" not in names:
        raise _fail("the vertex element has no x and y properties")
    keys = ["x", "y", "z"] if "z" in names else ["x", "y"]
    return np.stack([np.asarray(columns(k), np.float64) for k in keys], axis=1)


def _weights(names: list[str], columns: Callable[[str], Any]) -> np.ndarray | None:
    """(n,) float64 from the vertices' ``weight`` property (a point set's masses), if any."""
    return np.asarray(columns("weight"), np.float64) if "weight" in names else None


PlyArrays = tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]


def read_ply(data: bytes, max_elements: int | None = None) -> PlyArrays | None:
    """(vertices (n, d) float64, triangles (t, 3) int64 or None (polygons fanned), edges
    (m, 2) int64 or None, the vertices' ``weight`` property (n,) float64 or None), or None
    when the layout needs a general parser (ASCII faces of several sizes, list properties on
    other elements)."""
    fmt, elements, body = _header(data)
    _check_counts(elements, max_elements)
    if fmt == "ascii":
        return _read_ascii(data, elements, body)
    return _read_binary(data, elements, body, _FORMATS[fmt])


def _list_count(e: _Element, k: int) -> str:
    """The count type of list property ``k`` of ``e``."""
    count = e.props[k][2]
    assert count is not None  # a list property's
    return count


def _face_list(e: _Element) -> int | None:
    """Index of the face element's corner list among its properties."""
    for k, (name, _, lt) in enumerate(e.props):
        if lt is not None and name in _FACE_LISTS:
            return k
    return None


def _fan(polygons: np.ndarray) -> np.ndarray:
    """(m, k) polygons as (m (k - 2), 3) triangles, each polygon's fan in file order."""
    k = polygons.shape[1]
    if k == 3:
        return polygons
    fans = np.stack([polygons[:, [0, c, c + 1]] for c in range(1, k - 1)], axis=1)
    return fans.reshape(-1, 3)


def _mixed_faces(
    data: bytes, elements: list[_Element], e: _Element, k: int, offset: int, order: str
) -> tuple[np.ndarray, int]:
    """Faces of several sizes, record by record (the layout gives no shortcut); (triangles
    (t, 3) int64, offset after them)."""
    before = np.dtype([(n, order + t) for n, t, _ in e.props[:k]]).itemsize
    after = np.dtype([(n, order + t) for n, t, _ in e.props[k + 1 :]]).itemsize
    count_t, index_t = np.dtype(order + _list_count(e, k)), np.dtype(order + e.props[k][1])
    triangles: list[tuple[int, int, int]] = []
    at = offset
    for r in range(e.count):
        if at + before + count_t.itemsize > len(data):
            raise _cut_short(elements, e, r)
        corners = _corner_count(np.frombuffer(data, count_t, 1, at + before)[0].item(), r)
        start = at + before + count_t.itemsize
        if start + corners * index_t.itemsize + after > len(data):
            raise _cut_short(elements, e, r)
        idx = np.frombuffer(data, index_t, corners, start).astype(np.int64)
        triangles.extend((idx[0], idx[c], idx[c + 1]) for c in range(1, corners - 1))
        at = start + corners * index_t.itemsize + after
    return np.array(triangles, np.int64).reshape(-1, 3), at


def _read_binary(data: bytes, elements: list[_Element], offset: int, order: str) -> PlyArrays | None:
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    edges: np.ndarray | None = None
    weights: np.ndarray | None = None
    for e in elements:
        if e.fixed:
            dtype = np.dtype([(n, order + t) for n, t, _ in e.props])
            need = dtype.itemsize * e.count
            if offset + need > len(data):
                raise _cut_short(elements, e, (len(data) - offset) // max(dtype.itemsize, 1))
            records = np.frombuffer(data, dtype, e.count, offset)
            if e.name == "vertex":
                vertices = _coordinates(list(dtype.names or ()), lambda k: records[k])
                weights = _weights(list(dtype.names or ()), lambda k: records[k])
            elif e.name == "edge" and {"vertex1", "vertex2"} <= set(dtype.names or ()):
                edges = np.stack([records["vertex1"], records["vertex2"]], axis=1).astype(np.int64)
            offset += need
            continue
        k = _face_list(e) if e.name == "face" else None
        if k is None or sum(lt is not None for _, _, lt in e.props) != 1:
            return None  # lists elsewhere: the general parser
        if e.count == 0:
            faces = np.zeros((0, 3), np.int64)
            continue
        # the corners of the first face fix the record size; every count equal to it proves
        # the layout (each record then starts where the view puts it)
        head = np.dtype([(n, order + (lt or t)) for n, t, lt in e.props[:k]] + [("n", order + _list_count(e, k))])
        if offset + head.itemsize > len(data):
            raise _cut_short(elements, e, 0)
        corners = _corner_count(np.frombuffer(data, head, 1, offset)["n"][0].item(), 0)
        fields: list[Any] = [(n, order + t) for n, t, _ in e.props[:k]] + [("n", order + _list_count(e, k))]
        fields += [("v", order + e.props[k][1], (corners,))] if corners else []
        fields += [(n, order + t) for n, t, _ in e.props[k + 1 :]]
        dtype = np.dtype(fields)
        face_records: np.ndarray | None = None
        if offset + dtype.itemsize * e.count <= len(data):
            face_records = np.frombuffer(data, dtype, e.count, offset)
            if not np.all(face_records["n"] == corners):
                face_records = None
        if face_records is None:  # faces of several sizes (or cut short): record by record
            faces, offset = _mixed_faces(data, elements, e, k, offset, order)
            continue
        faces = _fan(face_records["v"].astype(np.int64))
        offset += dtype.itemsize * e.count
    if vertices is None:
        raise _fail("the file has no vertex element")
    return vertices, faces, edges, weights


def _read_ascii(data: bytes, elements: list[_Element], offset: int):
    if any(not e.fixed for e in elements if e.name != "face"):
        return None
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy warns where it stops at a word that is no number
        numbers = np.fromstring(data[offset:].decode("ascii", "replace"), sep=" ")
    vertices = faces = edges = weights = None
    at = 0
    for e in elements:
        if e.fixed:
            width = len(e.props)
            block = numbers[at : at + width * e.count]
            if block.size < width * e.count:
                raise _cut_short(elements, e, block.size // max(width, 1))
            block = block.reshape(e.count, width)
            names = [n for n, _, _ in e.props]
            if e.name == "vertex":
                vertices = _coordinates(names, lambda k: block[:, names.index(k)])
                weights = _weights(names, lambda k: block[:, names.index(k)])
            elif e.name == "edge" and {"vertex1", "vertex2"} <= set(names):
                edges = block[:, [names.index("vertex1"), names.index("vertex2")]].astype(np.int64)
            at += width * e.count
            continue
        k = _face_list(e)
        if k is None or sum(lt is not None for _, _, lt in e.props) != 1:
            return None
        if e.count == 0:
            faces = np.zeros((0, 3), np.int64)
            continue
        if at + k >= numbers.size:
            raise _cut_short(elements, e, 0)
        corners = _corner_count(numbers[at + k], 0)
        width = len(e.props) + corners
        block = numbers[at : at + width * e.count]
        if block.size == width * e.count and np.all((block := block.reshape(e.count, width))[:, k] == corners):
            faces = _fan(_indices(block[:, k + 1 : k + 1 + corners]))
            at += width * e.count
        else:  # faces of several sizes (or cut short): record by record
            faces, at = _ascii_mixed(numbers, elements, e, k, at)
    if vertices is None:
        raise _fail("the file has no vertex element")
    return vertices, faces, edges, weights


def _indices(values: np.ndarray) -> np.ndarray:
    """Corner indices read as numbers, as int64: whole numbers only (0.5 is no vertex)."""
    if not np.all(np.isfinite(values)) or not np.all(values == np.round(values)):
        bad = float(values[~(np.isfinite(values) & (values == np.round(values)))].flat[0])
        raise _fail(f"a face index is not an integer: {bad:.10g}")
    return values.astype(np.int64)


def _ascii_mixed(numbers: np.ndarray, elements: list[_Element], e: _Element, k: int, at: int) -> tuple[np.ndarray, int]:
    """ASCII faces of several sizes, record by record; (triangles (t, 3) int64, position
    after them)."""
    after = len(e.props) - k - 1
    triangles: list[tuple[int, int, int]] = []
    for r in range(e.count):
        if at + k >= numbers.size:
            raise _cut_short(elements, e, r)
        corners = _corner_count(numbers[at + k], r)
        start = at + k + 1
        if start + corners + after > numbers.size:
            raise _cut_short(elements, e, r)
        idx = _indices(numbers[start : start + corners])
        triangles.extend((idx[0], idx[c], idx[c + 1]) for c in range(1, corners - 1))
        at = start + corners + after
    return np.array(triangles, np.int64).reshape(-1, 3), at
