"""Shapes the tests build themselves (so a fresh clone tests itself), and a legacy VTK writer."""

from __future__ import annotations

import json
import struct

import numpy as np
import trimesh


def icosphere(subdivisions=1, radius=1.0):
    """(vertices (n, 3), faces (m, 3)) of an icosphere, outward normals."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def deform(x, amplitude=0.1, seed=0):
    """A smooth random deformation x + a sin(W x + phase), W random."""
    rng = np.random.default_rng(seed)
    d = x.shape[1]
    W = rng.standard_normal((d, d))
    phase = rng.uniform(0, 2 * np.pi, d)
    return x + amplitude * np.sin(x @ W + phase)


def ellipse(n=40, a=1.0, b=0.6, closed=True):
    """(vertices (n, 2), edges) of a closed (or open) ellipse, counter-clockwise."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=not closed)
    x = np.stack([a * np.cos(t), b * np.sin(t)], 1)
    idx = np.arange(n)
    edges = np.stack([idx, (idx + 1) % n], 1) if closed else np.stack([idx[:-1], idx[1:]], 1)
    return x, edges


def helix(n=40, turns=1.5, radius=1.0, pitch=0.5):
    """(vertices (n, 3), edges) of an open helix."""
    t = np.linspace(0, 2 * np.pi * turns, n)
    x = np.stack([radius * np.cos(t), radius * np.sin(t), pitch * t / (2 * np.pi)], 1)
    idx = np.arange(n)
    return x, np.stack([idx[:-1], idx[1:]], 1)


def disk2d(n=16, radius=1.0):
    """(vertices (n + 1, 2), faces) of a planar fan-triangulated disk (a 2D surface)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x = np.concatenate([[[0.0, 0.0]], radius * np.stack([np.cos(t), np.sin(t)], 1)])
    idx = np.arange(n)
    return x, np.stack([np.zeros(n, int), 1 + idx, 1 + (idx + 1) % n], 1)


def random_rotation(d, seed=0):
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((d, d)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def write_vtk(path, vertices, cells, *, binary=False, layout="legacy", section=None, version=None):
    """Write legacy VTK POLYDATA: ``cells`` a list of index lists.

    layout "legacy" ([k, i_1 .. i_k] per cell) or "offsets" (the 5.1 OFFSETS/CONNECTIVITY
    layout); ``section`` POLYGONS, LINES or TRIANGLE_STRIPS (default from the cell sizes).
    """
    v = np.asarray(vertices, np.float64)
    if v.shape[1] == 2:
        v = np.concatenate([v, np.zeros((len(v), 1))], 1)
    cells = [list(map(int, c)) for c in cells]
    if section is None:
        section = "LINES" if all(len(c) == 2 for c in cells) else "POLYGONS"
    version = version or ("5.1" if layout == "offsets" else "4.2")
    out = bytearray()
    out += f"# vtk DataFile Version {version}\nwritten by the tests\n{'BINARY' if binary else 'ASCII'}\n".encode()
    out += b"DATASET POLYDATA\n"
    out += f"POINTS {len(v)} double\n".encode()
    out += (
        v.astype(">f8").tobytes() + b"\n"
        if binary
        else ("\n".join(" ".join("%.17g" % c for c in row) for row in v) + "\n").encode()
    )
    if layout == "legacy":
        flat = [x for c in cells for x in [len(c), *c]]
        out += f"{section} {len(cells)} {len(flat)}\n".encode()
        if binary:
            out += np.asarray(flat, ">i4").tobytes() + b"\n"
        else:
            out += ("\n".join(" ".join(map(str, [len(c), *c])) for c in cells) + "\n").encode()
    else:
        offsets = np.cumsum([0] + [len(c) for c in cells])
        conn = [x for c in cells for x in c]
        out += f"{section} {len(offsets)} {len(conn)}\n".encode()
        for name, arr in (("OFFSETS", offsets), ("CONNECTIVITY", conn)):
            out += f"{name} vtktypeint64\n".encode()
            if binary:
                out += np.asarray(arr, ">i8").tobytes() + b"\n"
            else:
                out += (" ".join(map(str, arr)) + "\n").encode()
    out += f"POINT_DATA {len(v)}\nSCALARS s float 1\nLOOKUP_TABLE default\n".encode()
    out += (" ".join("0" for _ in range(len(v))) + "\n").encode() if not binary else np.zeros(len(v), ">f4").tobytes()
    with open(path, "wb") as fh:
        fh.write(bytes(out))
    return path


def shape(x, el, name=None):
    """A service Shape from (vertices, faces or edges), telling them apart by width."""
    from service.domain.shapes import from_arrays

    el = np.asarray(el)
    if el.shape[1] == 3:
        return from_arrays(x, faces=el, name=name)
    return from_arrays(x, edges=el, name=name)


def cylinder_piece(n_theta=8, n_z=4, angle=np.pi, radius=1.0, height=1.5):
    """(vertices, faces) of an open piece of a cylinder (a boundary all round)."""
    th = np.linspace(0, angle, n_theta)
    z = np.linspace(0, height, n_z)
    T, Z = np.meshgrid(th, z, indexing="ij")
    x = np.stack([radius * np.cos(T), radius * np.sin(T), Z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_theta - 1), np.arange(n_z - 1), indexing="ij")
    a, b, c, d = i * n_z + j, (i + 1) * n_z + j, (i + 1) * n_z + j + 1, i * n_z + j + 1
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return x, faces


def open_square(n=4, size=1.0, z=1.0, bump=None):
    """(vertices, faces) of a flat square grid at height z (3D), optionally with z + bump(x, y)."""
    g = np.linspace(0, size, n)
    X, Y = np.meshgrid(g, g, indexing="ij")
    Z = np.full_like(X, z) if bump is None else z + bump(X, Y)
    x = np.stack([X, Y, Z], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return x, faces


def book(pages=3):
    """(vertices, faces): `pages` triangles sharing the edge (0, 1), a non-manifold edge."""
    spine = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    tips = [[np.cos(a), np.sin(a), 0.5] for a in np.linspace(0, 2 * np.pi, pages, endpoint=False) + 0.3]
    faces = [[0, 1, 2 + k] for k in range(pages)]
    return np.array(spine + tips), np.array(faces)


def glb_placing(instances: int, depth: int = 0) -> bytes:
    """A GLB placing one triangle ``instances`` times (one node each), or with ``depth``
    2^depth times through a chain of nodes that each place the next one twice."""
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(positions)}],
        "bufferViews": [{"buffer": 0, "byteLength": len(positions)}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "nodes": [{"mesh": 0, "translation": [k, 0, 0]} for k in range(instances)],
        "scenes": [{"nodes": list(range(instances))}],
    }
    if depth:
        doc["nodes"] = [{"children": [k + 1, k + 1], "translation": [1, 0, 0]} for k in range(depth)]
        doc["nodes"].append({"mesh": 0})
        doc["scenes"] = [{"nodes": [0]}]
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(positions), 0x004E4942)
    chunks += positions
    return b"glTF" + struct.pack("<II", 2, 12 + len(chunks)) + chunks
