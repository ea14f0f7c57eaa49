"""Write the test shapes shipped in tests/data/: generated here (no third-party data), in the
layouts real tools write. Deterministic: running it again gives the same bytes.

    python tests/data/make.py

- skulls/       2D outlines of a few hundred units, as Deformetrica stores its skulls:
                legacy ASCII VTK 3.0, POINTS float with z = 0, edges as 2-point POLYGONS;
                whole outlines and open pieces of them (``*_piece_1``, ``*_piece_4``)
- hippocampi/   closed surfaces of ~160 vertices (deformed ellipsoids, tens of units), ASCII
                VTK POLYGONS as Deformetrica writes them, one in BINARY VTK 5.1 (OFFSETS and
                CONNECTIVITY), and ``template.vtk`` byte-identical to ``sub-02.vtk``
- starmen/      closed 2D star-shaped curves of 115 points, VTK LINES
- meshes/       one surface per other format: binary PLY, ASCII STL, OFF, GLB, and an OBJ
                with vt/vn lines, negative indices and quads
"""

from __future__ import annotations

import shutil
import struct
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from factories import deform, icosphere, write_vtk  # noqa: E402


def _vtk_deformetrica(path: Path, x: np.ndarray, cells: list[list[int]]) -> None:
    """The exact layout of Deformetrica's tutorial files: version 3.0, 'vtk output',
    POINTS float with 6 decimals, one cell a line."""
    v = np.zeros((len(x), 3))
    v[:, : x.shape[1]] = x
    lines = ["# vtk DataFile Version 3.0", "vtk output", "ASCII", "DATASET POLYDATA", f"POINTS {len(v)} float"]
    lines += ["%.6f %.6f %.6f" % tuple(p) for p in v]
    size = sum(len(c) + 1 for c in cells)
    lines.append(f"POLYGONS {len(cells)} {size}")
    lines += [" ".join(map(str, [len(c), *c])) for c in cells]
    path.write_text("\n".join(lines) + "\n")


def skull(seed: int, n: int = 200) -> np.ndarray:
    """(n, 2) a closed outline like a skull's profile, about 180 x 190 units, its points
    on a half-unit grid (hence corners, as in digitised outlines)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = 1.0 + 0.12 * np.cos(2 * t + 0.3) + 0.05 * np.sin(3 * t) + 0.03 * np.cos(5 * t + rng.uniform(0, 1))
    r *= 1.0 + 0.04 * rng.standard_normal()
    x = np.stack([90 * r * np.cos(t) - 25, 95 * r * np.sin(t) + 12], 1)
    x = deform(x / 100.0, 0.04, seed=seed) * 100.0
    # digitised on a half-unit grid, as the published skull outlines are
    return np.round(2.0 * x) / 2.0 + np.array([0.463592, -0.480583])


def star(seed: int, n: int = 115) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rng = np.random.default_rng(seed)
    arms = 1.0 + (0.45 + 0.1 * rng.uniform()) * np.cos(5 * t + 0.2 * rng.uniform())
    return np.stack([arms * np.cos(t), arms * np.sin(t)], 1)


def ring(n: int) -> list[list[int]]:
    return [[k, (k + 1) % n] for k in range(n)]


def write_ply_binary(path: Path, x, f) -> None:
    head = (
        f"ply\nformat binary_little_endian 1.0\ncomment generated for the tests\nelement vertex {len(x)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    body = np.asarray(x, "<f4").tobytes()
    body += b"".join(struct.pack("<B3i", 3, *map(int, tri)) for tri in f)
    path.write_bytes(head + body)


def write_stl_ascii(path: Path, x, f) -> None:
    out = ["solid generated"]
    for tri in f:
        a, b, c = x[tri]
        n = np.cross(b - a, c - a)
        n = n / np.linalg.norm(n)
        out += [f"  facet normal {n[0]:.9g} {n[1]:.9g} {n[2]:.9g}", "    outer loop"]
        out += [f"      vertex {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}" for p in (a, b, c)]
        out += ["    endloop", "  endfacet"]
    out.append("endsolid generated")
    path.write_text("\n".join(out) + "\n")


def write_off(path: Path, x, f) -> None:
    out = ["OFF", f"{len(x)} {len(f)} 0"]
    out += ["%.17g %.17g %.17g" % tuple(p) for p in x]
    out += ["3 " + " ".join(map(str, tri)) for tri in f]
    path.write_text("\n".join(out) + "\n")


def write_obj_uv_quads(path: Path) -> None:
    """A cube of 8 vertices and 6 quads, with texture coordinates, normals, and faces that
    reference v/vt/vn with negative indices (as exporters write after each object)."""
    v = [(x, y, z) for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    out = ["# a unit cube, generated for the tests", "mtllib cube.mtl", "o cube"]
    for k, p in enumerate(v):
        out.append("v %g %g %g" % p)
        out.append(f"vt {k / 8:.3f} {1 - k / 8:.3f}")
    out += ["vn 0 0 1", "usemtl none", "s off"]
    for q in quads:
        out.append("f " + " ".join(f"{i - 8}/{i + 1}/1" for i in q))
    path.write_text("\n".join(out) + "\n")


def write_glb(path: Path, x, f) -> None:
    import trimesh

    path.write_bytes(trimesh.Trimesh(x, f, process=False).export(file_type="glb"))


def main() -> None:
    for sub in ("skulls", "hippocampi", "starmen", "meshes"):
        shutil.rmtree(HERE / sub, ignore_errors=True)
        (HERE / sub).mkdir()
    for k, name in enumerate(("alpha", "beta", "gamma")):
        x = skull(k)
        _vtk_deformetrica(HERE / "skulls" / f"skull_{name}.vtk", x, ring(len(x)))
        for piece, (lo, hi) in ((1, (10, 24)), (4, (120, 150))):
            p = x[lo:hi]
            _vtk_deformetrica(
                HERE / "skulls" / f"skull_{name}_piece_{piece}.vtk", p, [[i, i + 1] for i in range(len(p) - 1)]
            )
    y, f = icosphere(2)
    y = y * np.array([12.0, 7.0, 5.0])
    for k in range(3):
        z = deform(y / 10.0, 0.08, seed=20 + k) * 10.0
        cells = f.tolist()
        if k == 1:
            write_vtk(HERE / "hippocampi" / f"sub-{k + 1:02d}.vtk", z, cells, binary=True, layout="offsets")
        else:
            _vtk_deformetrica(HERE / "hippocampi" / f"sub-{k + 1:02d}.vtk", z, cells)
    shutil.copyfile(HERE / "hippocampi" / "sub-02.vtk", HERE / "hippocampi" / "template.vtk")
    for k in range(2):
        s = star(k)
        write_vtk(HERE / "starmen" / f"star_{k}.vtk", s, ring(len(s)), section="LINES")
    m, g = icosphere(1)
    m = deform(m, 0.1, seed=5)
    write_ply_binary(HERE / "meshes" / "blob.ply", m, g)
    write_stl_ascii(HERE / "meshes" / "blob.stl", m, g)
    write_off(HERE / "meshes" / "blob.off", m, g)
    write_glb(HERE / "meshes" / "blob.glb", m, g)
    write_obj_uv_quads(HERE / "meshes" / "cube.obj")


if __name__ == "__main__":
    main()
