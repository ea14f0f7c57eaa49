"""Legacy VTK POLYDATA, ASCII or BINARY, cells in the 4.x or the 5.x layout."""

from __future__ import annotations

import numpy as np

from ..domain.errors import ShapeError
from ..domain.shapes import Shape, from_arrays, from_points

_VTK_TYPES = {
    "float": "f4",
    "double": "f8",
    "int": "i4",
    "unsigned_int": "u4",
    "short": "i2",
    "unsigned_short": "u2",
    "char": "i1",
    "unsigned_char": "u1",
    "long": "i8",
    "unsigned_long": "u8",
    "vtktypeint64": "i8",
    "vtktypeint32": "i4",
    "vtkidtype": "i8",
}
_CELL_SECTIONS = ("VERTICES", "LINES", "POLYGONS", "TRIANGLE_STRIPS")
_STOP_SECTIONS = ("POINT_DATA", "CELL_DATA", "FIELD")
_KEYWORDS = ("POINTS",) + _CELL_SECTIONS + _STOP_SECTIONS + ("METADATA",)


class _AsciiStream:
    """Whitespace-separated tokens of an ASCII legacy VTK body."""

    def __init__(self, body: bytes):
        self.tokens = body.split()
        self.i = 0

    def done(self) -> bool:
        return self.i >= len(self.tokens)

    def peek(self) -> str:
        return self.tokens[self.i].decode("ascii", "replace") if not self.done() else ""

    def word(self) -> str:
        w = self.peek()
        self.i += 1
        return w

    def array(self, count: int, code: str, what: str) -> np.ndarray:
        chunk = self.tokens[self.i : self.i + count]
        if len(chunk) < count:
            raise ShapeError("unreadable", f"VTK file ends inside {what}: expected {count} numbers, found {len(chunk)}")
        self.i += count
        try:
            return np.array(chunk).astype(np.float64 if code[0] == "f" else np.int64)
        except (ValueError, OverflowError):
            raise ShapeError("unreadable", f"VTK {what} holds something that is not a number, or past int64") from None

    def skip_metadata(self) -> None:
        while not self.done() and self.peek() not in _KEYWORDS:
            self.i += 1


class _BinaryStream:
    """Keyword lines and big-endian arrays of a BINARY legacy VTK body."""

    def __init__(self, body: bytes):
        self.data = body
        self.pos = 0
        self.pending: list[str] = []

    def _skip_space(self):
        while self.pos < len(self.data) and self.data[self.pos] in b" \t\r\n":
            self.pos += 1

    def done(self) -> bool:
        if self.pending:
            return False
        self._skip_space()
        return self.pos >= len(self.data)

    def _line(self):
        self._skip_space()
        end = self.data.find(b"\n", self.pos)
        end = len(self.data) if end < 0 else end
        self.pending = self.data[self.pos : end].decode("ascii", "replace").split()
        self.pos = end + 1

    def peek(self) -> str:
        if self.pending:
            return self.pending[0]
        # look without moving: binary data may follow, whose bytes can look like spaces
        rest = self.data[self.pos : self.pos + 24].split(maxsplit=1)
        return rest[0].decode("ascii", "replace") if rest else ""

    def word(self) -> str:
        if not self.pending:
            self._line()
        return self.pending.pop(0) if self.pending else ""

    def array(self, count: int, code: str, what: str) -> np.ndarray:
        self.pending = []
        dtype = np.dtype(">" + code)
        end = self.pos + count * dtype.itemsize
        if end > len(self.data):
            raise ShapeError("unreadable", f"VTK file ends inside {what}: expected {count} values")
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos = end
        return out.astype(np.float64 if code[0] == "f" else np.int64)

    def skip_metadata(self) -> None:
        # METADATA blocks end at an empty line
        end = self.data.find(b"\n\n", self.pos)
        self.pos = len(self.data) if end < 0 else end + 2
        self.pending = []


def _int(word: str, what: str) -> int:
    try:
        v = int(word)
    except ValueError:
        raise ShapeError("unreadable", f"VTK {what}: expected a count, found {word[:40]!r}") from None
    if v < 0:
        raise ShapeError("unreadable", f"VTK {what}: negative count {v}")
    if v >= 2**31:
        raise ShapeError("unreadable", f"VTK {what}: a count of {v} is more than any file here can hold")
    return v


def _read_cells(stream, section: str):
    """One cell section -> (offsets (c+1,), connectivity (k,)) in either cell layout."""
    n_cells = _int(stream.word(), section)
    size = _int(stream.word(), section)
    if stream.peek() == "OFFSETS":  # layout of file version 5.x
        stream.word()
        code = _VTK_TYPES.get(stream.word().lower(), "i8")
        offsets = stream.array(n_cells, code, f"{section} offsets")
        if stream.word() != "CONNECTIVITY":
            raise ShapeError("unreadable", f"VTK {section}: CONNECTIVITY must follow OFFSETS")
        code = _VTK_TYPES.get(stream.word().lower(), "i8")
        conn = stream.array(size, code, f"{section} connectivity")
        if n_cells == 0 or offsets[0] != 0 or np.any(np.diff(offsets) < 0) or offsets[-1] != size:
            if n_cells:
                raise ShapeError("unreadable", f"VTK {section}: offsets are not increasing from 0 to {size}")
            offsets = np.zeros(1, np.int64)
        return offsets, conn
    flat = stream.array(size, "i4", f"{section} cells")
    # legacy layout: [k, i_1 .. i_k] per cell
    if n_cells and flat.size % n_cells == 0 and flat.size // n_cells >= 1:
        k = flat.size // n_cells - 1
        if np.all(flat[:: k + 1] == k):
            offsets = np.arange(n_cells + 1, dtype=np.int64) * k
            conn = flat.reshape(n_cells, k + 1)[:, 1:].reshape(-1)
            return offsets, conn
    offsets = [0]
    conn = []
    pos = 0
    for _ in range(n_cells):
        if pos >= flat.size:
            raise ShapeError("unreadable", f"VTK {section}: {n_cells} cells announced, data ends early")
        k = int(flat[pos])
        if k < 0 or pos + 1 + k > flat.size:
            raise ShapeError("unreadable", f"VTK {section}: a cell of {k} points overruns the data")
        conn.append(flat[pos + 1 : pos + 1 + k])
        offsets.append(offsets[-1] + k)
        pos += 1 + k
    conn = np.concatenate(conn) if conn else np.zeros(0, np.int64)
    return np.asarray(offsets, np.int64), conn


def _runs(offsets: np.ndarray, drop: int):
    """For cells of n points giving n - drop pieces: (cell start, index within cell) per piece."""
    counts = np.diff(offsets)
    n = np.maximum(counts - drop, 0)
    start = np.repeat(offsets[:-1], n)
    local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    return start, local


def read_vtk(data: bytes, name: str | None = None) -> Shape:
    """Legacy VTK POLYDATA, ASCII or BINARY, cells in the 4.x or the 5.x layout.

    POLYGONS of 3+ points are fan-triangulated, 2-point POLYGONS and LINES are curve edges,
    TRIANGLE_STRIPS alternate orientation like VTK; POINTS with no LINES or POLYGONS are a
    point set of weight 1 each. Point and cell data are ignored.
    """
    head = data.split(b"\n", 4)
    if len(head) < 4 or not head[0].lstrip().lower().startswith(b"# vtk datafile"):
        raise ShapeError("unreadable", "not a legacy VTK file: the first line must be '# vtk DataFile Version ...'")
    mode = head[2].strip().upper()
    body = head[3] + b"\n" + (head[4] if len(head) > 4 else b"")
    stream: _AsciiStream | _BinaryStream
    if mode == b"ASCII":
        stream = _AsciiStream(body)
    elif mode == b"BINARY":
        stream = _BinaryStream(body)
    else:
        raise ShapeError(
            "unreadable", f"VTK: third line must be ASCII or BINARY, found {mode.decode(errors='replace')!r}"
        )
    if stream.word().upper() != "DATASET" or stream.word().upper() != "POLYDATA":
        raise ShapeError("unreadable", "VTK: only 'DATASET POLYDATA' is supported")

    points = None
    faces, edges = [], []
    while not stream.done():
        key = stream.word().upper()
        if key == "POINTS":
            n = _int(stream.word(), "POINTS")
            code = _VTK_TYPES.get(stream.word().lower())
            if code is None:
                raise ShapeError("unreadable", "VTK POINTS: unknown data type")
            points = stream.array(3 * n, code, "POINTS").reshape(n, 3)
        elif key in _CELL_SECTIONS:
            offsets, conn = _read_cells(stream, key)
            counts = np.diff(offsets)
            if key == "LINES":
                s, i = _runs(offsets, 1)
                edges.append(np.stack([conn[s + i], conn[s + i + 1]], 1))
            elif key == "POLYGONS":
                two = offsets[:-1][counts == 2]
                edges.append(np.stack([conn[two], conn[two + 1]], 1))
                s, i = _runs(offsets, 2)
                faces.append(np.stack([conn[s], conn[s + i + 1], conn[s + i + 2]], 1))
            elif key == "TRIANGLE_STRIPS":
                s, i = _runs(offsets, 2)
                odd = (i % 2).astype(bool)
                a, b = conn[s + i], conn[s + i + 1]
                faces.append(np.stack([np.where(odd, b, a), np.where(odd, a, b), conn[s + i + 2]], 1))
        elif key == "METADATA":
            stream.skip_metadata()
        elif key in _STOP_SECTIONS:
            break
        else:
            raise ShapeError("unreadable", f"VTK: unexpected section {key!r}")
    if points is None:
        raise ShapeError("unreadable", "VTK: the file has no POINTS section")
    f = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    e = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    if not len(f) and not len(e):  # POINTS (and VERTICES) alone: a point set of unit weights
        return from_points(points, name=name)
    return from_arrays(points, faces=f, edges=e, name=name)
