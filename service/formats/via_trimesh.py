"""STL and GLB (and PLY layouts that ``ply.read_ply`` leaves) through trimesh, without its
processing: no merging (but STL's exactly equal corners), reordering or removal of faces."""

from __future__ import annotations

import io
import warnings

import numpy as np

from ..domain.errors import ShapeError, TooLarge
from ..domain.shapes import Shape, from_arrays, from_points
from . import glb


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
        found = [(t, loaded.geometry.get(g)) for _, t, g in placed]
        meshes = [(t, g) for t, g in found if isinstance(g, trimesh.Trimesh)]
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


def from_ply(
    vertices: np.ndarray,
    faces: np.ndarray | None,
    edges: np.ndarray | None,
    weights: np.ndarray | None = None,
    name: str | None = None,
) -> Shape:
    """A shape from read_ply's arrays: a surface, or a curve of its edges (faces win when a
    file has both, as in trimesh), or a point set of vertices alone (weighted by their
    ``weight`` property, else 1 each)."""
    if faces is not None and len(faces):
        return from_arrays(vertices, faces=faces, name=name)
    if edges is not None and len(edges):
        return from_arrays(vertices, edges=edges, name=name)
    return from_points(vertices, weights, name=name)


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
