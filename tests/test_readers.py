"""Reading shapes: every format, real files, and every rejection with its exact message."""

import json

import numpy as np
import pytest
import trimesh

from service.domain.shapes import ShapeError, from_arrays
from service.formats.readers import format_from_name, read_shape

from factories import ellipse, icosphere, write_vtk


def _trimesh_bytes(x, f, fmt):
    return trimesh.Trimesh(x, f, process=False).export(file_type=fmt)


@pytest.mark.parametrize("fmt", ["ply", "obj", "off", "glb", "stl"])
def test_trimesh_formats_round_trip(fmt, tmp_path):
    x, f = icosphere(1)
    data = _trimesh_bytes(x, f, fmt)
    path = tmp_path / f"sphere.{fmt}"
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    s = read_shape(path)
    assert s.kind == "surface" and s.dim == 3 and s.name == f"sphere.{fmt}"
    assert s.n_elements == len(f) and s.dropped == 0
    if fmt == "stl":  # no shared vertices in STL: equal ones are merged, first seen first
        assert s.n_vertices == len(x)
    else:
        np.testing.assert_allclose(s.vertices, x, rtol=1e-6)
        np.testing.assert_array_equal(s.faces, f)
    # the geometry is the same either way: the same triangles in space
    np.testing.assert_allclose(
        np.sort(s.vertices[s.faces].reshape(-1, 9), axis=0), np.sort(x[f].reshape(-1, 9), axis=0), rtol=1e-6, atol=1e-7
    )


def test_obj_polygons_are_fan_triangulated_and_order_kept():
    obj = b"v 0 0 1\nv 1 0 1\nv 1 1 1\nv 0.5 1.5 1\nv 0 1 1\nv 5 5 5\nf 1 2 3 4 5\n"
    s = read_shape(obj, "obj")
    np.testing.assert_array_equal(s.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    assert s.n_vertices == 6  # the unreferenced vertex is kept


@pytest.mark.parametrize("binary", [False, True], ids=["ascii", "binary"])
@pytest.mark.parametrize("layout", ["legacy", "offsets"])
def test_vtk_polygons(binary, layout, tmp_path):
    x, f = icosphere(1)
    quads = [[0, 1, 2, 3]]  # a quad is fanned into (0, 1, 2), (0, 2, 3)
    path = write_vtk(tmp_path / "s.vtk", x, [*f.tolist(), *quads], binary=binary, layout=layout)
    s = read_shape(path)
    assert s.kind == "surface" and s.dim == 3
    np.testing.assert_array_equal(s.faces[: len(f)], f)
    np.testing.assert_array_equal(s.faces[len(f) :], [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(s.vertices, x)


@pytest.mark.parametrize("binary", [False, True], ids=["ascii", "binary"])
@pytest.mark.parametrize("layout", ["legacy", "offsets"])
def test_vtk_lines_and_two_point_polygons_are_curves(binary, layout, tmp_path):
    x, e = ellipse(12)
    polyline = [list(range(12)) + [0]]  # one LINES cell: a closed polyline
    a = read_shape(write_vtk(tmp_path / "a.vtk", x, polyline, binary=binary, layout=layout, section="LINES"))
    b = read_shape(write_vtk(tmp_path / "b.vtk", x, e.tolist(), binary=binary, layout=layout, section="POLYGONS"))
    for s in (a, b):
        assert s.kind == "curve" and s.dim == 2 and s.input_dim == 3
        np.testing.assert_array_equal(s.edges, e)
        np.testing.assert_allclose(s.vertices, x)


@pytest.mark.parametrize("binary", [False, True], ids=["ascii", "binary"])
def test_vtk_triangle_strips_alternate_orientation(binary, tmp_path):
    x = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [2, 0, 0.5]], float)
    s = read_shape(write_vtk(tmp_path / "t.vtk", x, [[0, 1, 2, 3, 4]], binary=binary, section="TRIANGLE_STRIPS"))
    np.testing.assert_array_equal(s.faces, [[0, 1, 2], [2, 1, 3], [2, 3, 4]])
    n = np.cross(x[s.faces[:, 1]] - x[s.faces[:, 0]], x[s.faces[:, 2]] - x[s.faces[:, 0]])
    assert np.all(n[:, 2] < 0)  # consistently oriented


def test_json_surface_and_curve():
    x, f = icosphere(1)
    s = read_shape(json.dumps({"vertices": x.tolist(), "faces": f.tolist(), "name": "ico"}).encode(), "json")
    assert (s.kind, s.dim, s.name) == ("surface", 3, "ico")
    c = read_shape(json.dumps({"vertices": [[0, 0], [1, 0], [1, 1]], "edges": [[0, 1], [1, 2]]}).encode(), "json")
    assert (c.kind, c.dim, c.n_elements) == ("curve", 2, 2)


def test_degenerate_elements_are_dropped_and_counted():
    x = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1], [2, 0, 1]], float)
    s = from_arrays(x, faces=[[0, 1, 2], [0, 0, 1], [0, 1, 3]])  # repeated index, collinear
    assert s.n_elements == 1 and s.dropped == 2
    c = from_arrays(x, edges=[[0, 1], [1, 1], [2, 3]])
    assert c.n_elements == 2 and c.dropped == 1


def test_format_from_name():
    assert format_from_name("a/b/Skull.VTK") == "vtk"
    assert format_from_name("x.STL") == "stl"


def test_collection_meshes(collection):
    assert len(collection.meshes) >= 5
    for path in collection.meshes:
        s = read_shape(path)
        assert s.kind == "surface" and s.dim == 3 and s.n_elements > 0, path.name


def test_collection_vtk_files(collection):
    for path in collection.starmen:
        s = read_shape(path)
        assert (s.kind, s.dim, s.n_vertices, s.n_elements) == ("curve", 2, 115, 115), path.name
    for path in collection.skulls + [p for pair in collection.skull_pieces for p in pair]:
        s = read_shape(path)  # 2-point POLYGONS: curves, stored with z = 0
        assert (s.kind, s.dim, s.input_dim) == ("curve", 2, 3) and s.n_elements > 0, path.name
    for path in collection.hippocampi:
        s = read_shape(path)
        assert (s.kind, s.dim) == ("surface", 3) and s.n_elements > 0, path.name


@pytest.mark.real_data
def test_real_files_as_published(real_dir):
    starman = read_shape(real_dir / "starmen" / "starmen_0.vtk")
    assert (starman.kind, starman.dim, starman.n_vertices, starman.n_elements) == ("curve", 2, 115, 115)
    hippo = read_shape(real_dir / "hippocampi" / "sub-ADNI002S0729_ses-M00.vtk")
    assert (hippo.kind, hippo.dim, hippo.n_vertices) == ("surface", 3, 475)
    for path in sorted(real_dir.glob("*/*.vtk")):
        assert read_shape(path).n_elements > 0, path.name


# ------------------------------------------------------------------ rejections

TRI = [[0, 1, 2]]
V3 = [[0, 0, 1], [1, 0, 1], [0, 1, 1]]


@pytest.mark.parametrize(
    "call,code,message",
    [
        (
            lambda: from_arrays([], faces=TRI),
            "wrong-dimension",
            "vertices must be an (n, 2) or (n, 3) array, got shape (0,)",
        ),
        (lambda: from_arrays(np.zeros((0, 3)), faces=TRI), "empty", "the shape has no vertices"),
        (lambda: from_arrays(V3, faces=[]), "no-elements", "the shape has no faces and no edges"),
        (lambda: from_arrays(V3), "no-elements", "the shape has no faces and no edges"),
        (
            lambda: from_arrays([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]], faces=TRI),
            "non-finite",
            "vertex 1 has a non-finite coordinate (NaN or infinity)",
        ),
        (
            lambda: from_arrays([[0, 0, np.inf], [np.nan, 0, 0], [0, 1, 0]], faces=TRI),
            "non-finite",
            "vertex 0 has a non-finite coordinate (NaN or infinity) (and 1 more)",
        ),
        (
            lambda: from_arrays(V3, faces=[[0, 1, 3]]),
            "index-out-of-range",
            "face 0 refers to vertex 3, but there are only 3 vertices (indices start at 0)",
        ),
        (lambda: from_arrays(V3, edges=[[0, 1], [1, -1]]), "negative-index", "edge 1 has a negative vertex index -1"),
        (
            lambda: from_arrays(V3, faces=TRI, edges=[[0, 1]]),
            "mixed-elements",
            "the shape has both faces and edges: give a surface (faces) or a curve (edges), not both",
        ),
        (
            lambda: from_arrays([[0, 0, 0, 0]] * 3, faces=TRI),
            "wrong-dimension",
            "vertices must be an (n, 2) or (n, 3) array, got shape (3, 4)",
        ),
        (lambda: from_arrays(V3, faces=[[0, 1]]), "wrong-dimension", "faces must be an (m, 3) array, got shape (1, 2)"),
        (lambda: from_arrays(V3, faces=[[0, 1, 1.5]]), "bad-array", "faces must hold integer vertex indices"),
        (
            lambda: from_arrays([["a", 0, 0]] * 3, faces=TRI),
            "bad-array",
            "vertices must be an array of numbers: could not convert string to float: 'a'",
        ),
        (
            lambda: from_arrays([[0, 0, 0], [1, 0, 0], [2, 0, 0]], faces=TRI),
            "no-elements",
            "all 1 faces have zero area: nothing is left to compare",
        ),
        (
            lambda: read_shape(b"solid x", "xyz"),
            "unknown-format",
            "unknown format 'xyz': expected one of ply, obj, stl, off, glb, vtk, json, csv",
        ),
        (lambda: read_shape(b"   ", "ply"), "empty", "the file is empty"),
        (
            lambda: read_shape(b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET UNSTRUCTURED_GRID\n", "vtk"),
            "unreadable",
            "VTK: only 'DATASET POLYDATA' is supported",
        ),
        (
            lambda: read_shape(b"hello\nworld\nASCII\nDATASET POLYDATA\n", "vtk"),
            "unreadable",
            "not a legacy VTK file: the first line must be '# vtk DataFile Version ...'",
        ),
        (
            lambda: read_shape(
                b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 1 0 0\n", "vtk"
            ),
            "unreadable",
            "VTK file ends inside POINTS: expected 9 numbers, found 6",
        ),
        (
            lambda: read_shape(
                b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n"
                b"0 0 0 1 0 0 0 1 0\nPOLYGONS 1 4\n3 0 1 2\nLINES 1 3\n2 0 1\n",
                "vtk",
            ),
            "mixed-elements",
            "the shape has both faces and edges: give a surface (faces) or a curve (edges), not both",
        ),
        (
            lambda: read_shape(b"{not json", "json"),
            "unreadable",
            "not valid JSON: Expecting property name enclosed in double quotes: line 1 column 2 (char 1)",
        ),
        (
            lambda: read_shape(b'{"vertices": [[0, 0]], "triangles": []}', "json"),
            "bad-array",
            "unknown JSON fields: triangles",
        ),
        (lambda: read_shape(b"ply\nformat ascii 1.0\nelement vertex 2\nend_header\n", "ply"), "unreadable", None),
    ],
)
def test_rejections(call, code, message):
    with pytest.raises(ShapeError) as err:
        call()
    assert err.value.code == code
    if message is not None:
        assert str(err.value) == message
    else:
        assert str(err.value).startswith("could not read the PLY data")
