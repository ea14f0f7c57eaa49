"""Wavefront OBJ: vertices and faces (or polylines), read strictly; texture coordinates,
normals, groups and materials ignored."""

from __future__ import annotations

import numpy as np

from ..domain.errors import ShapeError, TooLarge
from ..domain.shapes import Shape, from_arrays, from_points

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
    fan-triangulated, ``l`` polylines give curve edges; ``v`` records alone are a point set.
    Indices may be 1-based or negative (relative to the vertices read so far); ``v/vt/vn``
    references keep only the ``v``.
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
    if not faces and not edges:  # vertices alone: a point set
        return from_points(np.array(vertices), name=name)
    return from_arrays(
        np.array(vertices),
        faces=np.array(faces, np.int64).reshape(-1, 3),
        edges=np.array(edges, np.int64).reshape(-1, 2),
        name=name,
    )
