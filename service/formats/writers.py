"""Shapes -> files: JSON arrays, legacy VTK POLYDATA and PLY, in the upload's vertex order
(point sets: JSON, PLY and CSV, with their weights).

What is written is what gradients index: the vertices as uploaded (as many columns as the
upload had) and the faces or edges kept at ingestion (degenerate ones were dropped then).
Every file written here reads back through ``service.readers`` to the same shape.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Literal, get_args

import numpy as np

from ..domain.shapes import Shape

GeometryFormat = Literal["json", "vtk", "ply", "csv"]
CurveCells = Literal["lines", "polygons"]
GEOMETRY_FORMATS: tuple[str, ...] = get_args(GeometryFormat)
CURVE_CELLS: tuple[str, ...] = get_args(CurveCells)


def upload_vertices(shape: Shape) -> np.ndarray:
    """(n, input_dim) float64: the vertices with the columns they were uploaded with."""
    if shape.input_dim == shape.dim:
        return shape.vertices
    out = np.zeros((shape.n_vertices, shape.input_dim))
    out[:, : shape.dim] = shape.vertices
    return out


def _number(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same float64


ROWS_A_CHUNK = 8192  # rows of vertices or elements written at a time: a download's text is never whole


def _rows_json(a: np.ndarray, chunk: int) -> Iterator[bytes]:
    """An array as the text of a JSON list (of lists, for 2D), ``chunk`` rows at a time."""
    yield b"["
    for i in range(0, len(a), chunk):
        text = json.dumps(a[i : i + chunk].tolist())[1:-1]
        yield ((", " if i else "") + text).encode()
    yield b"]"


def stream_json(shape: Shape, chunk: int = ROWS_A_CHUNK) -> Iterator[bytes]:
    """``{"vertices", "faces" | "edges", "name"}`` (a point set: ``{"points", "weights",
    "name"}``): the body ``POST /shapes`` takes."""
    if shape.weights is not None:
        yield b'{"points": '
        yield from _rows_json(upload_vertices(shape), chunk)
        yield b', "weights": '
        yield from _rows_json(shape.weights, chunk)
        yield f', "name": {json.dumps(shape.name)}}}'.encode()
        return
    key = "faces" if shape.kind == "surface" else "edges"
    yield b'{"vertices": '
    yield from _rows_json(upload_vertices(shape), chunk)
    yield f', "{key}": '.encode()
    yield from _rows_json(shape.elements, chunk)
    yield f', "name": {json.dumps(shape.name)}}}'.encode()


def _points(shape: Shape, chunk: int) -> Iterator[bytes]:
    """The vertices as text lines of 3 coordinates (planar ones at z = 0)."""
    for i in range(0, shape.n_vertices, chunk):
        v = np.zeros((min(chunk, shape.n_vertices - i), 3))
        v[:, : shape.dim] = shape.vertices[i : i + chunk]
        yield "".join(" ".join(_number(c) for c in row) + "\n" for row in v).encode()


def _cells(elements: np.ndarray, chunk: int) -> Iterator[bytes]:
    """Faces or edges as text lines: their corner count, then their indices."""
    k = elements.shape[1]
    for i in range(0, len(elements), chunk):
        yield "".join(f"{k} " + " ".join(map(str, row)) + "\n" for row in elements[i : i + chunk].tolist()).encode()


def stream_vtk(
    shape: Shape, curve_cells: str = "lines", title: str | None = None, chunk: int = ROWS_A_CHUNK
) -> Iterator[bytes]:
    """ASCII legacy VTK (version 4.2, the layout ParaView and Deformetrica read) POLYDATA.

    Points always have 3 coordinates (planar shapes at z = 0, as VTK stores 2D data);
    faces are POLYGONS; curve edges are LINES, or 2-point POLYGONS with
    ``curve_cells="polygons"`` (the layout of Deformetrica's 2D tutorial curves).
    """
    if curve_cells not in CURVE_CELLS:
        raise ValueError(f"curve_cells must be one of {', '.join(CURVE_CELLS)}")
    title = (title or shape.name or "currents-service shape").replace("\n", " ")[:255]
    yield f"# vtk DataFile Version 4.2\n{title}\nASCII\nDATASET POLYDATA\nPOINTS {shape.n_vertices} double\n".encode()
    yield from _points(shape, chunk)
    el = shape.elements
    section = "POLYGONS" if shape.kind == "surface" or curve_cells == "polygons" else "LINES"
    yield f"{section} {len(el)} {len(el) * (el.shape[1] + 1)}\n".encode()
    yield from _cells(el, chunk)


def stream_ply(shape: Shape, chunk: int = ROWS_A_CHUNK) -> Iterator[bytes]:
    """ASCII PLY of a surface (``stream`` refuses a curve): double-precision x y z vertices,
    triangle faces; of a point set, vertices with their ``weight`` and no faces."""
    if shape.weights is not None:
        yield (
            "ply\nformat ascii 1.0\ncomment written by currents-service: a point set\n"
            f"element vertex {shape.n_vertices}\nproperty double x\nproperty double y\nproperty double z\n"
            "property double weight\nend_header\n"
        ).encode()
        for i in range(0, shape.n_vertices, chunk):
            v = np.zeros((min(chunk, shape.n_vertices - i), 4))
            v[:, : shape.dim] = shape.vertices[i : i + chunk]
            v[:, 3] = shape.weights[i : i + chunk]
            yield "".join(" ".join(_number(c) for c in row) + "\n" for row in v).encode()
        return
    yield (
        "ply\nformat ascii 1.0\ncomment written by currents-service\n"
        f"element vertex {shape.n_vertices}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {shape.n_elements}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    yield from _points(shape, chunk)
    yield from _cells(shape.elements, chunk)


def stream_csv(shape: Shape, chunk: int = ROWS_A_CHUNK) -> Iterator[bytes]:
    """A point set as CSV: a header ``x,y[,z],w``, then a point a row (the upload's columns)."""
    assert shape.weights is not None, "CSV output holds point sets"
    v = upload_vertices(shape)
    yield (",".join("xyz"[: v.shape[1]]) + ",w\n").encode()
    for i in range(0, len(v), chunk):
        rows = np.concatenate([v[i : i + chunk], shape.weights[i : i + chunk, None]], axis=1)
        yield "".join(",".join(_number(c) for c in row) + "\n" for row in rows).encode()


# what a format cannot hold, and where to turn instead
NO_OUTPUT = {
    ("curve", "ply"): "PLY output holds surfaces and point sets: ask for format=json or vtk for a curve",
    ("points", "vtk"): "VTK output holds surfaces and curves: ask for format=json, ply or csv for a point set "
    "(they keep its weights)",
    ("surface", "csv"): "CSV output holds point sets: ask for format=json, vtk or ply for a surface",
    ("curve", "csv"): "CSV output holds point sets: ask for format=json or vtk for a curve",
}

MEDIA_TYPES = {
    "json": "application/json",
    "vtk": "application/octet-stream",
    "ply": "application/octet-stream",
    "csv": "text/csv",
}


def stream(shape: Shape, fmt: str, curve_cells: str = "lines") -> tuple[Iterator[bytes], str]:
    """(bytes of ``shape`` in ``fmt`` a few thousand rows at a time, media type); ``fmt``
    one of ``GEOMETRY_FORMATS``; ValueError where the format cannot hold the shape
    (``NO_OUTPUT``)."""
    if (shape.kind, fmt) in NO_OUTPUT:
        raise ValueError(NO_OUTPUT[(shape.kind, fmt)])
    if fmt == "csv":
        return stream_csv(shape), MEDIA_TYPES[fmt]
    if fmt == "json":
        return stream_json(shape), MEDIA_TYPES[fmt]
    if fmt == "vtk":
        return stream_vtk(shape, curve_cells), MEDIA_TYPES[fmt]
    if fmt == "ply":
        return stream_ply(shape), MEDIA_TYPES[fmt]
    raise ValueError(f"unknown geometry format {fmt!r}: expected one of {', '.join(GEOMETRY_FORMATS)}")


def write(shape: Shape, fmt: str, curve_cells: str = "lines") -> tuple[bytes, str]:
    """(bytes, media type) of ``shape`` in ``fmt``, whole (files the CLI writes)."""
    parts, media = stream(shape, fmt, curve_cells)
    return b"".join(parts), media
