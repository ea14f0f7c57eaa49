"""The PLY reader (service/formats/ply.py): every layout it maps against trimesh's reading of
the same bytes, the layouts it leaves to trimesh, lying headers, and the memory an upload
of a large PLY costs a real server."""

import struct

import httpx
import numpy as np
import pytest
import trimesh

from service.domain.errors import ShapeError, TooLarge
from service.formats.ply import read_ply
from service.formats.readers import read_shape
from service.formats.via_trimesh import read_trimesh

from factories import deform, icosphere
from helpers import Server, free_port

FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _ply(fmt, vertices, faces=None, edges=None, vertex_extra=(), face_extra_after=False, corner_type="int"):
    """PLY bytes of (n, d) vertices with optional extra vertex properties ((name, type,
    values)), faces (m, k) and edges (m, 2)."""
    d = vertices.shape[1]
    names = "xyz"[:d]
    head = ["ply", f"format {fmt} 1.0", "comment made by tests/test_ply.py", f"element vertex {len(vertices)}"]
    head += [f"property double {c}" for c in names] + [f"property {t} {n}" for n, t, _ in vertex_extra]
    if faces is not None:
        head += [f"element face {len(faces)}", f"property list uchar {corner_type} vertex_indices"]
        if face_extra_after:
            head += ["property uchar quality"]
    if edges is not None:
        head += [f"element edge {len(edges)}", "property int vertex1", "property int vertex2"]
    head += ["end_header"]
    out = ("\n".join(head) + "\n").encode()
    codes = {"double": "d", "float": "f", "uchar": "B", "int": "i", "short": "h"}
    if fmt == "ascii":
        lines = []
        for k, v in enumerate(vertices):
            lines.append(" ".join([repr(float(c)) for c in v] + [str(e[2][k]) for e in vertex_extra]))
        for f in faces if faces is not None else []:
            lines.append(" ".join([str(len(f))] + [str(int(i)) for i in f] + (["7"] if face_extra_after else [])))
        for e in edges if edges is not None else []:
            lines.append(f"{e[0]} {e[1]}")
        return out + ("\n".join(lines) + "\n").encode()
    o = FORMATS[fmt]
    body = bytearray()
    for k, v in enumerate(vertices):
        body += struct.pack(o + "d" * d, *v)
        for _, t, values in vertex_extra:
            body += struct.pack(o + codes[t], values[k])
    for f in faces if faces is not None else []:
        body += struct.pack(o + "B" + codes[corner_type] * len(f), len(f), *map(int, f))
        if face_extra_after:
            body += struct.pack(o + "B", 7)
    for e in edges if edges is not None else []:
        body += struct.pack(o + "ii", *map(int, e))
    return out + bytes(body)


def _mesh():
    x, f = icosphere(2)
    return deform(x, 0.1, seed=4), f


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_each_encoding_reads_as_trimesh_reads_it(fmt):
    x, f = _mesh()
    extra = [("nx", "float", np.linspace(0, 1, len(x))), ("red", "uchar", np.arange(len(x)) % 256)]
    data = _ply(fmt, x, f, vertex_extra=extra, face_extra_after=True)
    arrays = read_ply(data)
    assert arrays is not None  # mapped, not left to the general parser
    ours, theirs = read_shape(data, "ply"), read_trimesh(data, "ply")
    np.testing.assert_array_equal(ours.vertices, theirs.vertices)
    np.testing.assert_array_equal(ours.elements, theirs.elements)
    np.testing.assert_array_equal(ours.vertices, x)  # doubles kept to the bit


def test_quads_are_fanned_in_file_order():
    x = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1]], float)
    quads = np.array([[0, 1, 2, 3], [0, 1, 5, 4]])
    shape = read_shape(_ply("binary_little_endian", x, quads), "ply")
    np.testing.assert_array_equal(shape.elements, [[0, 1, 2], [0, 2, 3], [0, 1, 5], [0, 5, 4]])


def test_planar_vertices_and_edge_curves():
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    xy = np.stack([np.cos(t), np.sin(t)], 1)
    edges = np.stack([np.arange(40), (np.arange(40) + 1) % 40], 1)
    for fmt in FORMATS:
        shape = read_shape(_ply(fmt, xy, edges=edges), "ply")
        assert shape.kind == "curve" and shape.input_dim == 2
        np.testing.assert_array_equal(shape.elements, edges)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
def test_binary_faces_of_several_sizes_are_read_record_by_record(fmt):
    # (trimesh refuses these: "PLY is unexpected length")
    x = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 1]], float)
    faces = [np.array([0, 1, 2, 3]), np.array([1, 4, 2]), np.array([1, 4, 5, 2])]
    shape = read_shape(_ply(fmt, x, faces, face_extra_after=True), "ply")
    np.testing.assert_array_equal(shape.elements, [[0, 1, 2], [0, 2, 3], [1, 4, 2], [1, 4, 5], [1, 5, 2]])
    with pytest.raises(ShapeError) as err:
        read_shape(_ply(fmt, x, faces)[:-3], "ply")
    assert str(err.value) == (
        "could not read the PLY data: the header announces 6 vertices and 3 faces, the body "
        "holds 6 and 2: the file is cut short"
    )


def test_ascii_faces_of_several_sizes_are_read_record_by_record():
    """(Once left to trimesh's lenient parser, which stored files whose counts lied.)"""
    x = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], float)
    data = _ply("ascii", x, [np.array([0, 1, 2, 3]), np.array([1, 4, 2])])
    assert read_ply(data)[1].tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]  # the quad fanned
    assert read_shape(data, "ply").n_elements == 3


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_a_body_cut_short_is_an_error_not_a_smaller_mesh(fmt):
    x, f = _mesh()
    data = _ply(fmt, x, f)
    cut = data[: len(data) - (40 if fmt != "ascii" else 30)]
    with pytest.raises(ShapeError) as err:
        read_shape(cut, "ply")
    assert err.value.code == "unreadable"
    assert f"the header announces {len(x)} vertices and {len(f)} faces, the body holds {len(x)} and " in str(err.value)
    assert str(err.value).endswith("the file is cut short")


def test_counts_beyond_the_limit_are_refused_from_the_header_alone():
    # a header that announces 10^9 faces over a body of a few bytes: refused before anything
    # is allocated or read
    data = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    data += b"property float z\nelement face 1000000000\nproperty list uchar int vertex_indices\nend_header\n"
    data += b"\x00" * 36
    with pytest.raises(TooLarge) as err:
        read_shape(data, "ply", max_elements=50_000)
    assert str(err.value) == (
        "the PLY header announces 1000000000 face records, more than the limit of 50000 (CURRENTS_MAX_ELEMENTS)"
    )


@pytest.mark.parametrize(
    "header,detail",
    [
        (b"plx\n", "it does not start with 'ply'"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n", "no 'end_header' line in its first MiB"),
        (b"ply\nelement vertex 1\nproperty float x\nend_header\n", "the header has no 'format ascii|"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quaternion x\nend_header\n",
            "header line 4 is not a PLY header line",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nproperty float v\nend_header\n0 0\n",
            "the vertex element has no x and y properties",
        ),
    ],
)
def test_malformed_headers_say_what_is_wrong(header, detail):
    with pytest.raises(ShapeError) as err:
        read_ply(header)
    assert detail in str(err.value)


def test_a_large_binary_ply_upload_costs_a_bounded_amount_of_server_memory(tmp_path):
    # 1.3M faces, 24 MiB: the reader maps the file; what the upload keeps (the shape, its
    # currents, varifold and normal-cycle representations, the store's blobs) bounds the rest
    s = trimesh.creation.icosphere(subdivisions=8)
    x, f = np.asarray(s.vertices), np.asarray(s.faces)
    data = trimesh.Trimesh(x * (1 + 0.05 * np.sin(3 * x[:, [1, 2, 0]])), f, process=False).export(file_type="ply")
    port = free_port()
    with Server(tmp_path, port, CURRENTS_MAX_ELEMENTS="2000000", CURRENTS_MAX_UPLOAD_MB="100") as server:

        def hwm_mb():
            for line in open(f"/proc/{server.proc.pid}/status"):
                if line.startswith("VmHWM"):
                    return int(line.split()[1]) / 1024

        before = hwm_mb()
        r = httpx.post(server.url + "/shapes", files={"file": ("big.ply", data)}, timeout=120)
        assert r.status_code == 201, r.text
        assert r.json()["n_elements"] == len(f)
        grown = hwm_mb() - before
    per_face = grown * 2**20 / len(f)
    # measured 780 bytes a face (1,021 MiB); with trimesh's reader and the old blob copies 940
    assert per_face < 900, f"{grown:.0f} MiB, {per_face:.0f} bytes a face"
