"""Files -> ``Shape``: the table of loaders, one format a module: PLY (ply.py), OFF (off.py),
OBJ (obj.py), legacy VTK POLYDATA (vtk.py), JSON arrays (json_arrays.py) and CSV point sets
(csv_points.py) read strictly; vertices with no faces or edges are a point set (kind
``points``, weighted by a PLY ``weight`` property, a CSV ``w`` column or JSON ``weights``);
STL and GLB (its scene counted first: glb.py) through trimesh (via_trimesh.py).

The vertex rows of a shape are the file's vertex records in file order (gradients come back
in that order), whatever texture coordinates or normals the file also holds; the exception is
STL, which has no shared vertices: there, exactly equal coordinates are merged, in order of
first appearance.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..domain.errors import ShapeError, TooLarge, UnknownFormat
from ..domain.shapes import Shape, from_arrays, from_points
from .csv_points import read_csv
from .json_arrays import read_json
from .obj import read_obj
from .off import read_off
from .ply import read_ply
from .via_trimesh import from_ply, read_trimesh
from .vtk import read_vtk

Loader = Callable[[bytes, "str | None", "int | None"], Shape]  # (data, name, max_elements) -> Shape


def _ply(data: bytes, name: str | None, max_elements: int | None) -> Shape:
    arrays = read_ply(data, max_elements)  # None: a layout read_ply leaves to trimesh
    return read_trimesh(data, "ply", name, max_elements) if arrays is None else from_ply(*arrays, name=name)


def _off(data: bytes, name: str | None, max_elements: int | None) -> Shape:
    vertices, faces = read_off(data, max_elements)
    if not len(faces):  # vertices alone: a point set
        return from_points(vertices, name=name)
    return from_arrays(vertices, faces=faces, name=name)


# one loader a format, each in a module of its own
LOADERS: dict[str, Loader] = {
    "ply": _ply,
    "obj": read_obj,
    "stl": lambda data, name, max_elements: read_trimesh(data, "stl", name, max_elements),
    "off": _off,
    "glb": lambda data, name, max_elements: read_trimesh(data, "glb", name, max_elements),
    "vtk": lambda data, name, max_elements: read_vtk(data, name),
    "json": read_json,
    "csv": read_csv,
}
FORMATS = tuple(LOADERS)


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
    return check_size(LOADERS[fmt](data, name, max_elements), max_elements)


def check_size(shape: Shape, max_elements: int | None) -> Shape:
    """``shape``, or ShapeError ``too-large`` past ``max_elements`` faces (edges) or vertices."""
    if max_elements is not None and max(shape.n_elements + shape.dropped, shape.n_vertices) > max_elements:
        raise TooLarge(
            f"the shape has {shape.n_vertices} vertices and {shape.n_elements + shape.dropped} "
            f"elements, more than the limit of {max_elements} (CURRENTS_MAX_ELEMENTS)"
        )
    return shape
