"""Files -> ``Shape``: PLY (ply.py), OFF (off.py), OBJ, legacy VTK POLYDATA and JSON arrays read
here, each strictly; STL and GLB (its scene counted first: glb.py) through trimesh.

The vertex rows of a shape are the file's vertex records in file order (gradients come back
in that order), whatever texture coordinates or normals the file also holds; the exception is
STL, which has no shared vertices: there, exactly equal coordinates are merged, in order of
first appearance.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np

from ..domain.errors import ShapeError, TooLarge, UnknownFormat
from ..domain.shapes import Shape, check_name, from_arrays
from . import glb, jsontext
from .off import read_off
from .ply import read_ply

FORMATS = ("ply", "obj", "stl", "off", "glb", "vtk", "json")


def format_from_name(filename: str) -> str:
    """The format named by a file's extension (``.VTK`` -> ``vtk``), or raise."""
    suffix = Path(filename).suffix.lower().lstrip(".")
    if suffix == "gltf":
        raise UnknownFormat("glTF with external buffers is not supported: send the binary .glb")
    return normalise_format(suffix or filename)


def normalise_format(fmt: str) -> str:
    f = (fmt or "").lower().lstrip(".")
    if f not in FORMATS:
        raise UnknownFormat(f"unknown format {fmt!r}: expected one of {', '.join(FORMATS)}")
    return f


def read_shape(source, format: str | None = None, name: str | None = None, max_elements: int | None = None) -> Shape:
    """Read a shape from a path or from the bytes of a file.

    Parameters
    ----------
    source : str | Path | bytes
    format : one of ``FORMATS``; by default from the file name's extension.
    name : a label kept on the shape (defaults to the file name).
    max_elements : refuse shapes with more faces (edges) or vertices than this.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        if format is None:
            raise UnknownFormat("the format must be given for data without a file name")
        data = bytes(source)
    else:
        path = Path(source)
        format = format or format_from_name(path.name)
        name = name or path.name
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ShapeError("unreadable", f"cannot read {path}: {exc.strerror}") from None
    fmt = normalise_format(format)
    if not data.strip():
        raise ShapeError("empty", "the file is empty")
    if fmt == "vtk":
        shape = read_vtk(data, name)
    elif fmt == "json":
        shape = read_json(data, name, max_elements)
    elif fmt == "obj":
        shape = read_obj(data, name, max_elements)
    elif fmt == "ply" and (arrays := read_ply(data, max_elements)) is not None:
        shape = _from_ply(*arrays, name=name)
    elif fmt == "off":
        vertices, faces = read_off(data, max_elements)
        shape = from_arrays(vertices, faces=faces, name=name)
    else:
        shape = read_trimesh(data, fmt, name, max_elements)
    return check_size(shape, max_elements)


def check_size(shape: Shape, max_elements: int | None) -> Shape:
    """``shape``, or ShapeError ``too-large`` past ``max_elements`` faces (edges) or vertices."""
    if max_elements is not None and max(shape.n_elements + shape.dropped, shape.n_vertices) > max_elements:
        raise TooLarge(
            f"the shape has {shape.n_vertices} vertices and {shape.n_elements + shape.dropped} "
            f"elements, more than the limit of {max_elements} (CURRENTS_MAX_ELEMENTS)"
        )
    return shape


# ---------------------------------------------------------------- Wavefront OBJ

# statements that carry no geometry of ours: texture coordinates, normals, groups, materials
_OBJ_IGNORED = {
    "vt",
    "vn",
    "vp",
    "o",
    "g",
    "s",
    "usemtl",
    "mtllib",
    "cstype",
    "deg",
    "curv",
    "curv2",
    "surf",
    "parm",
    "trim",
    "hole",
    "scrv",
    "sp",
    "end",
    "con",
    "mg",
    "bevel",
    "c_interp",
    "d_interp",
    "lod",
    "shadow_obj",
    "trace_obj",
    "ctech",
    "stech",
    "bmat",
    "step",
    "p",
}


def _count_obj(data: bytes, max_elements: int | None) -> None:
    """``TooLarge`` before an OBJ is parsed when its ``v``, ``f`` or ``l`` lines alone pass
    ``max_elements`` (each is at least one vertex, face or edge)."""
    if max_elements is None:
        return
    for key, what in ((b"v", "vertex"), (b"f", "face"), (b"l", "line")):
        n = sum(data.count(b"\n" + key + sep) + data.startswith(key + sep) for sep in (b" ", b"\t"))
        if n > max_elements:
            raise TooLarge(
                f"the OBJ file has {n} {what} lines, more than the limit of {max_elements} (CURRENTS_MAX_ELEMENTS)"
            )


def read_obj(data: bytes, name: str | None = None, max_elements: int | None = None) -> Shape:
    """Wavefront OBJ: ``v`` records are the vertices, in file order; ``f`` polygons are
    fan-triangulated, ``l`` polylines give curve edges. Indices may be 1-based or negative
    (relative to the vertices read so far); ``v/vt/vn`` references keep only the ``v``.
    Past ``max_elements`` of anything, ``TooLarge`` (counted before parsing, and as it goes)."""
    _count_obj(data, max_elements)
    limit = max_elements if max_elements is not None else float("inf")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # only comments and names can hold such bytes
    vertices: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    edges: list[tuple[int, int]] = []

    def index(token: str, lineno: int) -> int:
        ref = token.split("/", 1)[0]
        try:
            k = int(ref)
        except ValueError:
            raise ShapeError("unreadable", f"OBJ line {lineno}: {token!r} is not a vertex reference") from None
        if k == 0:
            raise ShapeError("index-out-of-range", f"OBJ line {lineno}: vertex index 0 (OBJ indices start at 1)")
        i = k - 1 if k > 0 else len(vertices) + k
        if not 0 <= i < len(vertices):
            raise ShapeError(
                "index-out-of-range", f"OBJ line {lineno}: vertex {k} does not exist ({len(vertices)} vertices so far)"
            )
        return i

    lines = text.splitlines()
    lineno = 0
    while lineno < len(lines):
        line = lines[lineno]
        lineno += 1
        while line.endswith("\\") and lineno < len(lines):  # continuation lines
            line = line[:-1] + " " + lines[lineno]
            lineno += 1
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        key, args = words[0], words[1:]
        if key == "v":
            if len(args) < 3:
                raise ShapeError("unreadable", f"OBJ line {lineno}: a vertex needs 3 coordinates, found {len(args)}")
            try:
                vertices.append([float(a) for a in args[:3]])
            except ValueError:
                raise ShapeError(
                    "unreadable", f"OBJ line {lineno}: vertex coordinates {' '.join(args[:3])!r} are not all numbers"
                ) from None
        elif key == "f":
            if len(args) < 3:
                raise ShapeError("unreadable", f"OBJ line {lineno}: a face needs 3 or more vertices, found {len(args)}")
            idx = [index(a, lineno) for a in args]
            faces.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
            if len(faces) > limit:  # polygons fan into more triangles than their lines
                raise TooLarge(
                    f"the OBJ file's faces pass the limit of {max_elements} triangles by line {lineno} "
                    "(CURRENTS_MAX_ELEMENTS)"
                )
        elif key == "l":
            if len(args) < 2:
                raise ShapeError("unreadable", f"OBJ line {lineno}: a line needs 2 or more vertices, found {len(args)}")
            idx = [index(a, lineno) for a in args]
            edges.extend(zip(idx[:-1], idx[1:]))
        elif key not in _OBJ_IGNORED:
            raise ShapeError("unreadable", f"OBJ line {lineno}: unknown statement {key[:40]!r}")
    if not vertices:
        raise ShapeError("empty", "the OBJ file has no vertices ('v' lines)")
    return from_arrays(
        np.array(vertices),
        faces=np.array(faces, np.int64).reshape(-1, 3),
        edges=np.array(edges, np.int64).reshape(-1, 2),
        name=name,
    )


# ---------------------------------------------------------------- trimesh formats


def _as_utf8_text(data: bytes, fmt: str) -> bytes:
    """ASCII STL files with bytes outside UTF-8 (names in Latin-1): transcoded, so that
    trimesh never guesses an encoding."""
    text_like = fmt == "stl" and data[:5].lower() == b"solid" and b"facet" in data[:4096]
    if not text_like:
        return data
    try:
        data.decode("utf-8")
        return data
    except UnicodeDecodeError:
        return data.decode("latin-1").encode("utf-8")


_TRIMESH_HINTS = {
    "ply": "the header does not match the body (counts, property types) or the body is cut short",
    "stl": "neither a complete binary STL (80-byte header, count, 50 bytes a triangle) nor ASCII 'solid ... "
    "facet' text",
    "glb": "not a complete binary glTF (magic 'glTF', JSON chunk, BIN chunk)",
}


def read_trimesh(data: bytes, fmt: str, name: str | None = None, max_elements: int | None = None) -> Shape:
    """STL, GLB (and PLY of layouts read_ply leaves) through trimesh, without its processing
    (no merging, no reordering, no removal of faces: validation and dropping happen here)."""
    import trimesh

    data = _as_utf8_text(data, fmt)
    if fmt == "glb":
        glb.check_counts(data, max_elements)  # before trimesh builds the scene
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # texture-coordinate noise that does not concern geometry
            loaded = trimesh.load(
                io.BytesIO(data), file_type=fmt, process=False, maintain_order=True, skip_materials=True
            )
    except Exception as exc:  # trimesh raises anything from ValueError to IndexError
        raise ShapeError(
            "unreadable",
            f"could not read the {fmt.upper()} data: {_TRIMESH_HINTS.get(fmt, 'the file is malformed')}"
            f" (the parser said: {type(exc).__name__}: {exc})",
        ) from None

    parts = []
    if isinstance(loaded, trimesh.Scene):
        # each placed geometry with its scene transform; visuals are not copied. The faces
        # of every placement are counted before any is built: a small file can place one
        # large mesh many times.
        try:
            placed = [(node, *loaded.graph[node]) for node in loaded.graph.nodes_geometry]
        except (RecursionError, KeyError, ValueError, IndexError, TypeError) as exc:
            raise ShapeError(
                "unreadable",
                f"the {fmt.upper()} scene graph is malformed (a cycle or a dangling node: {type(exc).__name__})",
            ) from None
        meshes = [(t, loaded.geometry.get(g)) for _, t, g in placed]
        meshes = [(t, g) for t, g in meshes if isinstance(g, trimesh.Trimesh)]
        total = sum(len(g.faces) for _, g in meshes)
        if max_elements is not None and total > max_elements:
            raise TooLarge(
                f"the {fmt.upper()} scene places {len(meshes)} meshes with {total} faces in "
                f"all, more than the limit of {max_elements} (CURRENTS_MAX_ELEMENTS)"
            )
        for transform, geom in meshes:
            v = np.asarray(geom.vertices, np.float64)
            v = v @ transform[:3, :3].T + transform[:3, 3]
            parts.append((v, np.asarray(geom.faces, np.int64)))
    elif isinstance(loaded, trimesh.Trimesh):
        parts.append((np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64)))
    if not parts:
        if fmt == "ply":
            _check_ply_counts(data, parts)
        raise ShapeError("no-elements", f"the {fmt.upper()} data holds no triangle mesh")

    if fmt == "ply":
        _check_ply_counts(data, parts)
    offsets = np.cumsum([0] + [len(v) for v, _ in parts])
    vertices = np.concatenate([v for v, _ in parts]) if parts else np.zeros((0, 3))
    faces = np.concatenate([f.reshape(-1, 3) + o for (_, f), o in zip(parts, offsets)])
    if fmt == "stl":
        vertices, faces = _merge_equal_vertices(vertices, faces)
    return from_arrays(vertices, faces=faces, name=name)


def _from_ply(vertices, faces, edges, name=None) -> Shape:
    """A shape from read_ply's arrays: a surface, or a curve of its edges (faces win when a
    file has both, as in trimesh)."""
    if faces is not None and len(faces):
        return from_arrays(vertices, faces=faces, name=name)
    if edges is not None and len(edges):
        return from_arrays(vertices, edges=edges, name=name)
    raise ShapeError("no-elements", "the PLY data holds no triangle mesh (no faces, no edges)")


def _check_ply_counts(data: bytes, parts) -> None:
    """The PLY header's vertex and face counts against what was read: a body cut short
    must not pass as a smaller mesh."""
    end = data.find(b"end_header")
    announced = {}
    for line in data[: max(end, 0)].decode("ascii", "replace").splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == "element" and words[2].isdigit():
            announced[words[1]] = int(words[2])
    got_v = sum(len(v) for v, _ in parts)
    got_f = sum(len(f) for _, f in parts)
    want_v, want_f = announced.get("vertex"), announced.get("face")
    if (want_v is not None and got_v < want_v) or (want_f is not None and got_f < want_f):
        raise ShapeError(
            "unreadable",
            f"could not read the PLY data: the header announces {want_v} vertices and "
            f"{want_f or 0} faces, the body holds {got_v} and {got_f}: the file is cut short",
        )


def _merge_equal_vertices(vertices: np.ndarray, faces: np.ndarray):
    """Merge bitwise-equal vertices, keeping the order of first appearance."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # unique rows sorted by first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return vertices[first[order]], rank[inverse.reshape(-1)][faces]


# ---------------------------------------------------------------- JSON arrays


def parse_json(data: bytes | str):
    """JSON text -> Python objects; ShapeError for text that is not JSON or nests deeper
    than any shape does."""
    try:
        with jsontext.collector_paused():
            return jsontext.loads(data)
    except RecursionError:
        raise ShapeError("unreadable", "not valid JSON: nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ShapeError("unreadable", f"not valid JSON: {exc}") from None


_ROWS_AT_ONCE = 1 << 16  # rows of a JSON array made into numpy at a time (the interpreter is free between)


def _numbers(value, field: str, integers: bool = False):
    """A nested list of JSON numbers (not strings, not booleans) as an array."""
    if isinstance(value, list) and len(value) > _ROWS_AT_ONCE:
        parts = [_numbers(value[k : k + _ROWS_AT_ONCE], field, integers) for k in range(0, len(value), _ROWS_AT_ONCE)]
        try:
            return np.concatenate(parts)
        except ValueError:
            raise ShapeError("bad-array", f"{field} must be a rectangular array: its rows differ in length") from None
    try:
        a = np.asarray(value)
    except (ValueError, TypeError):
        raise ShapeError("bad-array", f"{field} must be a rectangular array: its rows differ in length") from None
    if a.dtype.kind not in ("iu" if integers else "iuf") and a.size:
        what = "integer vertex indices" if integers else "numbers"
        raise ShapeError(
            "bad-array",
            f"{field} must hold {what}, not {a.dtype.kind == 'b' and 'booleans' or 'strings'}"
            if a.dtype.kind in "bUS"
            else f"{field} must be an array of {what}",
        )
    return a


def read_json(data, name: str | None = None, max_elements: int | None = None) -> Shape:
    """``{"vertices": [[x, y(, z)], ...], "faces": [[i, j, k], ...]}`` or ``"edges"``, as
    text or as already parsed JSON; lists longer than ``max_elements`` are refused before
    any array is made."""
    obj = parse_json(data) if isinstance(data, (bytes, bytearray, str)) else data
    if not isinstance(obj, dict) or "vertices" not in obj:
        raise ShapeError("bad-array", 'JSON shapes are objects with "vertices" and "faces" or "edges"')
    sizes = {k: len(obj[k]) if isinstance(obj.get(k), list) else 0 for k in ("vertices", "faces", "edges")}
    if max_elements is not None and max(sizes.values()) > max_elements:
        raise TooLarge(
            f"the shape has {sizes['vertices']} vertices and {sizes['faces'] or sizes['edges']} elements, "
            f"more than the limit of {max_elements} (CURRENTS_MAX_ELEMENTS)"
        )
    unknown = set(obj) - {"vertices", "faces", "edges", "name"}
    if unknown:
        raise ShapeError("bad-array", f"unknown JSON fields: {', '.join(sorted(unknown)[:5])}")
    label = obj.get("name")
    faces = None if obj.get("faces") is None else _numbers(obj["faces"], "faces", integers=True)
    edges = None if obj.get("edges") is None else _numbers(obj["edges"], "edges", integers=True)
    return from_arrays(
        _numbers(obj["vertices"], "vertices"),
        faces=faces,
        edges=edges,
        name=check_name(label) if label is not None else name,
    )


# ---------------------------------------------------------------- legacy VTK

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
    TRIANGLE_STRIPS alternate orientation like VTK. Point and cell data are ignored.
    """
    head = data.split(b"\n", 4)
    if len(head) < 4 or not head[0].lstrip().lower().startswith(b"# vtk datafile"):
        raise ShapeError("unreadable", "not a legacy VTK file: the first line must be '# vtk DataFile Version ...'")
    mode = head[2].strip().upper()
    body = head[3] + b"\n" + (head[4] if len(head) > 4 else b"")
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
    return from_arrays(points, faces=f, edges=e, name=name)
