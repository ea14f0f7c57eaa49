"""Shapes -> files: JSON arrays, legacy VTK POLYDATA and PLY, in the upload's vertex order.

What is written is what gradients index: the vertices as uploaded (as many columns as the
upload had) and the faces or edges kept at ingestion (degenerate ones were dropped then).
Every file written here reads back through ``service.readers`` to the same shape.
"""

from __future__ import annotations

import json

import numpy as np

from .shapes import Shape

GEOMETRY_FORMATS = ("json", "vtk", "ply")
CURVE_CELLS = ("lines", "polygons")


def upload_vertices(shape: Shape) -> np.ndarray:
    """(n, input_dim) float64: the vertices with the columns they were uploaded with."""
    if shape.input_dim == shape.dim:
        return shape.vertices
    out = np.zeros((shape.n_vertices, shape.input_dim))
    out[:, : shape.dim] = shape.vertices
    return out


def _number(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same float64


def to_json(shape: Shape) -> dict:
    """``{"vertices", "faces" | "edges", "name"}``: the body ``POST /shapes`` takes."""
    key = "faces" if shape.kind == "surface" else "edges"
    return {"vertices": upload_vertices(shape).tolist(), key: shape.elements.tolist(), "name": shape.name}


def to_vtk(shape: Shape, curve_cells: str = "lines", title: str | None = None) -> bytes:
    """ASCII legacy VTK (version 4.2, the layout ParaView and Deformetrica read) POLYDATA.

    Points always have 3 coordinates (planar shapes at z = 0, as VTK stores 2D data);
    faces are POLYGONS; curve edges are LINES, or 2-point POLYGONS with
    ``curve_cells="polygons"`` (the layout of Deformetrica's 2D tutorial curves).
    """
    if curve_cells not in CURVE_CELLS:
        raise ValueError(f"curve_cells must be one of {', '.join(CURVE_CELLS)}")
    v = np.zeros((shape.n_vertices, 3))
    v[:, : shape.dim] = shape.vertices
    title = (title or shape.name or "currents-service shape").replace("\n", " ")[:255]
    out = [f"# vtk DataFile Version 4.2\n{title}\nASCII\nDATASET POLYDATA\n", f"POINTS {len(v)} double\n"]
    out += [" ".join(_number(c) for c in row) + "\n" for row in v]
    el = shape.elements
    k = el.shape[1]
    section = "POLYGONS" if shape.kind == "surface" or curve_cells == "polygons" else "LINES"
    out.append(f"{section} {len(el)} {len(el) * (k + 1)}\n")
    out += [f"{k} " + " ".join(map(str, row)) + "\n" for row in el.tolist()]
    return "".join(out).encode()


def to_ply(shape: Shape) -> bytes:
    """ASCII PLY of a surface: double-precision x y z vertices, triangle faces."""
    if shape.kind != "surface":
        raise ValueError("PLY output holds surfaces: write a curve as json or vtk")
    v = np.zeros((shape.n_vertices, 3))
    v[:, : shape.dim] = shape.vertices
    head = (
        "ply\nformat ascii 1.0\ncomment written by currents-service\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {shape.n_elements}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = [" ".join(_number(c) for c in row) + "\n" for row in v]
    body += ["3 " + " ".join(map(str, row)) + "\n" for row in shape.elements.tolist()]
    return (head + "".join(body)).encode()


def write(shape: Shape, fmt: str, curve_cells: str = "lines") -> tuple[bytes, str]:
    """(bytes, media type) of ``shape`` in ``fmt`` (one of ``GEOMETRY_FORMATS``)."""
    if fmt == "json":
        return json.dumps(to_json(shape)).encode(), "application/json"
    if fmt == "vtk":
        return to_vtk(shape, curve_cells), "application/octet-stream"
    if fmt == "ply":
        return to_ply(shape), "application/octet-stream"
    raise ValueError(f"unknown geometry format {fmt!r}: expected one of {', '.join(GEOMETRY_FORMATS)}")
