"""Binary glTF (GLB): what a file places, counted from its JSON chunk before any mesh or
scene is built (a small file can place one mesh a million times, and a scene of a million
nodes costs gigabytes to build)."""

from __future__ import annotations

import struct

from ..domain.errors import ShapeError, TooLarge
from . import jsontext

MAX_NODES = 1 << 16  # nodes of a scene graph: a body, an organ or a bone holds far fewer
MAX_JSON = 8 << 20  # bytes of a GLB's JSON chunk (the scene; the geometry is in the BIN chunk)
_TRIANGLES = 4  # primitive modes: points 0, lines 1-3, triangles 4, strip 5, fan 6


def _fail(detail: str) -> ShapeError:
    return ShapeError("unreadable", f"could not read the GLB data: {detail}")


def header(data: bytes) -> dict:
    """The JSON chunk of a GLB file, parsed."""
    whole = "not a complete binary glTF (magic 'glTF', JSON chunk, BIN chunk)"
    if len(data) < 20 or data[:4] != b"glTF":
        raise _fail(f"{whole}: it does not start with the magic 'glTF'")
    length, kind = struct.unpack_from("<II", data, 12)
    if kind != 0x4E4F534A or 20 + length > len(data):  # "JSON"
        raise _fail(f"{whole}: its first chunk is not a complete JSON chunk")
    if length > MAX_JSON:
        raise TooLarge(
            f"the GLB's scene description (its JSON chunk) is {length / 2**20:.1f} MiB, more than "
            f"{MAX_JSON >> 20} MiB: a scene of that many nodes or accessors is not read"
        )
    try:
        with jsontext.collector_paused():  # a part at a time: a scene can be tens of MB of JSON
            doc = jsontext.loads(data[20 : 20 + length])
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise _fail(f"its JSON chunk is not JSON ({type(exc).__name__})") from None
    if not isinstance(doc, dict):
        raise _fail("its JSON chunk is not an object")
    return doc


def _list(doc: dict, key: str) -> list:
    value = doc.get(key, [])
    if not isinstance(value, list):
        raise _fail(f"'{key}' is not a list")
    return value


def _mesh_faces(doc: dict) -> list[int]:
    """Triangles of each mesh, from its primitives' accessor counts."""
    accessors = _list(doc, "accessors")

    def count(index) -> int:
        if not isinstance(index, int) or not 0 <= index < len(accessors) or not isinstance(accessors[index], dict):
            raise _fail(f"a primitive refers to accessor {index!r}, which does not exist")
        n = accessors[index].get("count", 0)
        if not isinstance(n, int) or n < 0:
            raise _fail(f"accessor {index} has a count of {n!r}")
        return n

    faces = []
    for mesh in _list(doc, "meshes"):
        total = 0
        for prim in mesh.get("primitives", []) if isinstance(mesh, dict) else []:
            if not isinstance(prim, dict) or prim.get("mode", _TRIANGLES) not in (4, 5, 6):
                continue
            corners = count(prim["indices"]) if "indices" in prim else count(prim.get("attributes", {}).get("POSITION"))
            total += corners // 3 if prim.get("mode", _TRIANGLES) == _TRIANGLES else max(corners - 2, 0)
        faces.append(total)
    return faces


def check_counts(data: bytes, max_elements: int | None) -> None:
    """``TooLarge`` when the scene places more triangles than ``max_elements`` (every
    placement of a mesh counted) or holds more than ``MAX_NODES`` nodes; ``ShapeError`` for
    a scene graph with a cycle or a dangling reference."""
    doc = header(data)
    nodes = _list(doc, "nodes")
    if len(nodes) > MAX_NODES:
        raise TooLarge(f"the GLB scene has {len(nodes)} nodes, more than {MAX_NODES}")
    faces = _mesh_faces(doc)

    def node(k) -> dict:
        if not isinstance(k, int) or not 0 <= k < len(nodes) or not isinstance(nodes[k], dict):
            raise _fail(f"the scene refers to node {k!r}, which does not exist")
        return nodes[k]

    def children(k: int) -> list:
        kids = node(k).get("children", [])
        return kids if isinstance(kids, list) else []

    def own(k: int) -> int:
        mesh = node(k).get("mesh")
        if mesh is None:
            return 0
        if not isinstance(mesh, int) or not 0 <= mesh < len(faces):
            raise _fail(f"node {k} refers to mesh {mesh!r}, which does not exist")
        return faces[mesh]

    scenes = _list(doc, "scenes")
    if scenes:
        pick = doc.get("scene", 0)
        scene = scenes[pick] if isinstance(pick, int) and 0 <= pick < len(scenes) else {}
        roots = scene.get("nodes", []) if isinstance(scene, dict) else []
    else:
        kids = {c for n in nodes if isinstance(n, dict) for c in n.get("children", []) or [] if isinstance(c, int)}
        roots = [k for k in range(len(nodes)) if k not in kids]
    # triangles placed under each node, children first (a node placed under several parents
    # counts once a placement: a product of fan-outs is what a file can hide)
    placed: dict[int, tuple[int, int]] = {}  # node -> (meshes, triangles) placed under it
    meshes = total = 0
    for root in roots if isinstance(roots, list) else []:
        stack, path = [(root, False)], set()
        while stack:
            k, done = stack.pop()
            if done:
                path.discard(k)
                under = [placed[c] for c in children(k)]
                placed[k] = (
                    int(node(k).get("mesh") is not None) + sum(m for m, _ in under),
                    own(k) + sum(f for _, f in under),
                )
                continue
            if k in placed:
                continue
            if k in path:
                raise _fail(f"the scene graph has a cycle through node {k}")
            node(k)  # exists
            path.add(k)
            stack.append((k, True))
            for c in children(k):
                if c in path:
                    raise _fail(f"the scene graph has a cycle through node {c}")
                stack.append((c, False))
        m, f = placed.get(root, (0, 0))
        meshes, total = meshes + m, total + f
    if max_elements is not None and total > max_elements:
        raise TooLarge(
            f"the GLB scene places {meshes} meshes with {total} faces in all, more than the limit of "
            f"{max_elements} (CURRENTS_MAX_ELEMENTS)"
        )
