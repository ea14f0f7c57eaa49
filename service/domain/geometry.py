"""Discrete representations of shapes, and the chain rule back to the vertices.

Each representation is a set of elements with a point (where the kernel looks) and an
attribute (what the pairing pairs), plus the exact map from element gradients to vertex
gradients. They depend on the shape only, not on the metric's parameters, and are kept on
the shape once computed.

    currents        point: face centre / edge midpoint    attribute: n_f = (e1 x e2) / 2 or t_e
    normal cycle    point: vertex                         attribute: U_i = sum of unit edge vectors
    varifold        point: face centre / edge midpoint    attribute: (unit normal u, weight |n|)
    nc_edges        point: edge midpoint (3D surfaces)    attribute: (edge vector, normal jump N_e)
    nc_boundary     point: boundary vertex                attribute: A_v (weighted unit edge vectors)
    measure         point: a point set's point               attribute: its weight w (a point mass)
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np

from .shapes import Shape


@dataclasses.dataclass(frozen=True)
class Elements:
    """Points and attributes of one representation of a shape.

    points : (m, p) float64
    attrs : (m, a) float64
    backprop : (gp (m, p), ga (m, a)) -> (n, dim) vertex gradient
    backprop_bound : (ep (m,), ea (m, parts)) -> (n,): bounds on the norms of the vertex
        gradient's rows from bounds on the norms of the element gradient's point part and
        attribute parts (the pairing's parts, ``PairKernel.parts``)
    """

    points: np.ndarray
    attrs: np.ndarray
    backprop: Callable[[np.ndarray, np.ndarray], np.ndarray]
    backprop_bound: Callable[[np.ndarray, np.ndarray], np.ndarray]

    @functools.cached_property
    def fields(self) -> np.ndarray:
        """(p + a, m) float64: the structure-of-arrays layout the kernels read (one array,
        so passing it as source and target packs it once)."""
        return np.ascontiguousarray(np.concatenate([self.points, self.attrs], axis=1).T)

    @functools.cached_property
    def memo(self) -> dict[Any, Any]:
        """What devices keep with these elements (their layouts, ``device.Device.pack``)."""
        return {}

    pdim = property(lambda self: self.points.shape[1], doc="point coordinates per element")
    adim = property(lambda self: self.attrs.shape[1], doc="attribute numbers per element")

    def vertex_gradient(self, grad_fields: np.ndarray) -> np.ndarray:
        """(m, p + a) element gradient -> (n, dim) vertex gradient."""
        return self.backprop(grad_fields[:, : self.pdim], grad_fields[:, self.pdim :])

    def vertex_gradient_bound(self, element_bounds: np.ndarray) -> np.ndarray:
        """(m, 1 + parts) bounds on an element gradient's errors (point part, attribute
        parts) -> (n,) bounds on the errors of the vertex gradient's rows (Euclidean norms)."""
        return self.backprop_bound(element_bounds[:, 0], element_bounds[:, 1:])


def _scatter(n: int, index: np.ndarray, values: np.ndarray) -> np.ndarray:
    """out[index[k]] += values[k] for (k, d) values; bincount per column is much faster
    than np.add.at."""
    out = np.empty((n, values.shape[1]))
    for c in range(values.shape[1]):
        out[:, c] = np.bincount(index, weights=values[:, c], minlength=n)
    return out


def _scatter_sum(n: int, index: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n,) out[index[k]] += values[k]."""
    return np.bincount(index, weights=values, minlength=n)


def _opposite_sides(x: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(m, 3) lengths of the side opposite each corner of triangles ``tri`` (m, 3): what
    bounds the derivative of (x_b - x_a) x (x_c - x_a) in that corner."""
    a, b, c = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
    return np.asarray(np.linalg.norm(np.stack([c - b, c - a, b - a], axis=1), axis=2))


def _currents_bound(shape: Shape, ep: np.ndarray, ea: np.ndarray) -> np.ndarray:
    # the transposed Jacobian of each corner: 1/3 (1/2 on an edge) of the point's, and
    # |d n_f / d x_corner| <= |opposite side| / 2 (1 for an edge vector)
    el, n = shape.elements, shape.n_vertices
    if shape.kind == "curve":
        per = 0.5 * ep + ea[:, 0]
        return _scatter_sum(n, el.T.reshape(-1), np.concatenate([per, per]))
    per = ep[:, None] / 3.0 + 0.5 * ea[:, :1] * _opposite_sides(shape.vertices, el)
    return _scatter_sum(n, el.T.reshape(-1), per.T.reshape(-1))


def _varifold_bound(shape: Shape, ep: np.ndarray, ea: np.ndarray) -> np.ndarray:
    w = representation(shape, "varifold").attrs[:, -1]
    # |(gu - <gu,u> u) / w + gw u| <= |gu| / w + |gw|
    return _currents_bound(shape, ep, (ea[:, 0] / w + ea[:, 1])[:, None])


def _unit_edge_bound(
    n: int, edges: np.ndarray, length: np.ndarray, weight: float | np.ndarray, e_used: np.ndarray, used: np.ndarray
) -> np.ndarray:
    """Bounds through U_v = sum_e weight_e unit(x_other - x_v) from bounds ``e_used`` on
    dE/dU at the vertices ``used``: |d unit(v) / dv| <= 1 / |v|."""
    full = np.zeros(n)
    full[used] = e_used
    per = np.abs(weight) * (full[edges[:, 0]] + full[edges[:, 1]]) / length
    return _scatter_sum(n, edges.T.reshape(-1), np.concatenate([per, per]))


def _normal_cycle_bound(shape: Shape, ep: np.ndarray, ea: np.ndarray) -> np.ndarray:
    el, n = shape.elements, shape.n_vertices
    _, length = _unit_edges(shape)
    used = np.unique(el.reshape(-1))
    out = _unit_edge_bound(n, el, length[:, 0], 1.0, ea[:, 0], used)
    out[used] += ep
    return out


def _currents(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """Face centres and area-weighted normals n_f = (x_b - x_a) x (x_c - x_a) / 2, or edge
    midpoints and vectors t_e = x_b - x_a. A planar surface's normal is its z component
    (the signed area), so its attribute has one number."""
    x, el = shape.vertices, shape.elements
    if shape.kind == "curve":
        a, b = x[el[:, 0]], x[el[:, 1]]
        return 0.5 * (a + b), b - a
    xa, e1, e2, xb, xc = _face_sides(shape)
    if shape.dim == 3:
        normals = 0.5 * _cross(e1, e2)
    else:
        normals = 0.5 * (e1[:, :1] * e2[:, 1:] - e1[:, 1:] * e2[:, :1])
    return (xa + xb + xc) / 3.0, normals


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m, 3) row-wise a x b: np.cross's arithmetic (the same bits) without its axis
    handling, which costs more than the products on a small mesh."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _face_sides(shape: Shape) -> tuple[np.ndarray, ...]:
    """(x_a, x_b - x_a, x_c - x_a, x_b, x_c), each (m, dim), of every triangle, the corners
    gathered at once."""
    xa, xb, xc = shape.vertices.take(shape.elements.T.reshape(-1), axis=0).reshape(3, len(shape.elements), shape.dim)
    return xa, xb - xa, xc - xa, xb, xc


CHAIN_KEPT_MAX = 1 << 18  # elements: a shape up to this size keeps its chain rule's constants


def _corner_sums(shape: Shape, rows: np.ndarray) -> np.ndarray:
    """(n, dim) each vertex's sum of ``rows`` (corners, dim), one row per element corner as
    ``elements.T.reshape(-1)`` lists them: ``_scatter``'s sums. A shape of at most
    CHAIN_KEPT_MAX elements keeps its corner incidence (n, corners) CSR, whose product gives
    the same bits (each vertex's rows added in the same order, from 0) in one call instead of
    one per column."""
    flat = shape.elements.T.reshape(-1)
    if len(shape.elements) > CHAIN_KEPT_MAX:
        return _scatter(shape.n_vertices, flat, rows)

    def incidence() -> Any:
        import scipy.sparse

        inc = scipy.sparse.csr_matrix(
            (np.ones(len(flat)), (flat, np.arange(len(flat)))), shape=(shape.n_vertices, len(flat))
        )
        inc.sort_indices()
        return inc

    return np.asarray(shape.cached_topology("corner incidence", incidence) @ rows)


def _halved_sides(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """(e1 / 2, e2 / 2) (m, dim) of every triangle, kept on a shape of at most CHAIN_KEPT_MAX
    elements."""

    def halved() -> tuple[np.ndarray, np.ndarray]:
        _, e1, e2, _, _ = _face_sides(shape)
        return 0.5 * e1, 0.5 * e2

    return halved() if len(shape.elements) > CHAIN_KEPT_MAX else shape.cached("halved sides", halved)


def _currents_backprop(shape: Shape, gc: np.ndarray, gn: np.ndarray) -> np.ndarray:
    if shape.kind == "curve":
        return _corner_sums(shape, np.concatenate([0.5 * gc - gn, 0.5 * gc + gn]))
    h1, h2 = _halved_sides(shape)
    # dE = gn . d(e1 x e2)/2 = de1 . (e2 x gn)/2 + de2 . (gn x e1)/2 (halving the sides
    # first is the same: a power of two)
    if shape.dim == 3:
        g1 = _cross(h2, gn)
        g2 = _cross(gn, h1)
    else:
        g1 = gn * np.stack([h2[:, 1], -h2[:, 0]], 1)
        g2 = gn * np.stack([-h1[:, 1], h1[:, 0]], 1)
    # the corners' rows (third - g1 - g2, third + g1, third + g2) written in place: on a
    # small mesh the temporaries and their concatenation cost as much as the arithmetic
    m = len(gc)
    rows = np.empty((3 * m, gc.shape[1]))
    third = np.divide(gc, 3.0, out=rows[m : 2 * m])
    np.add(third, g2, out=rows[2 * m :])
    np.subtract(third, g1, out=rows[:m])
    rows[:m] -= g2
    third += g1
    return _corner_sums(shape, rows)


def _unit_edges(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    v = shape.vertices[shape.elements[:, 1]] - shape.vertices[shape.elements[:, 0]]
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return v / length, length


def _normal_cycle(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """Curves only (eq. 37): for every vertex on an edge, U_i = sum over incident edges
    (i, j) of (x_j - x_i) / |x_j - x_i|. The constant c is applied by the metric."""
    if shape.kind != "curve":
        raise ValueError("the vertex normal cycle is defined for curves")
    u, _ = _unit_edges(shape)
    flat = shape.elements.T.reshape(-1)
    U = _scatter(shape.n_vertices, flat, np.concatenate([u, -u]))
    used = np.unique(flat)
    return shape.vertices[used], U[used]


def _normal_cycle_backprop(shape: Shape, gp: np.ndarray, gU: np.ndarray) -> np.ndarray:
    el, n = shape.elements, shape.n_vertices
    u, length = _unit_edges(shape)
    flat = el.T.reshape(-1)
    used = np.unique(flat)
    full = np.zeros((n, shape.dim))
    full[used] = gU
    g = full[el[:, 0]] - full[el[:, 1]]  # dE/du of each edge: U_a holds +u, U_b holds -u
    gv = (g - np.sum(g * u, axis=1, keepdims=True) * u) / length
    out = _corner_sums(shape, np.concatenate([-gv, gv]))
    out[used] += gp
    return out


def _varifold(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """Centres, unit normals (unit edge vectors) u = n / |n| and weights |n| (area, length)."""
    cur = representation(shape, "currents")
    w = np.linalg.norm(cur.attrs, axis=1, keepdims=True)
    return cur.points, np.concatenate([cur.attrs / w, w], axis=1)


def _varifold_backprop(shape: Shape, gc: np.ndarray, gattr: np.ndarray) -> np.ndarray:
    attrs = representation(shape, "varifold").attrs
    u, w = attrs[:, :-1], attrs[:, -1:]
    gu, gw = gattr[:, :-1], gattr[:, -1:]
    gn = (gu - np.sum(gu * u, axis=1, keepdims=True) * u) / w + gw * u
    return _currents_backprop(shape, gc, gn)


def _surface_edges(shape: Shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique edges of a triangle mesh and how each face side maps onto them.

    Returns edges (E, 2) with edges[:, 0] < edges[:, 1], and for the 3m face sides (face
    f's sides (p0,p1), (p1,p2), (p2,p0) at 3f .. 3f+2): side -> edge index, eps = +1 where
    the side runs along the edge's direction, else -1.
    """
    return shape.cached("surface-edges", lambda: _find_surface_edges(shape))


def _find_surface_edges(shape: Shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f, n = shape.elements, shape.n_vertices
    sides = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 1).reshape(-1, 2)
    lo, hi = sides.min(axis=1), sides.max(axis=1)
    keys, side_edge = np.unique(lo * n + hi, return_inverse=True)
    edges = np.stack([keys // n, keys % n], 1)
    eps = np.where(sides[:, 0] == lo, 1.0, -1.0)
    return edges, side_edge.reshape(-1), eps


def _unit_face_normals(shape: Shape) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(m, 3) unit normals u_f = m_f / |m_f| with m_f = e1 x e2, |m_f| (m, 1), and the sides
    e1 = x_b - x_a, e2 = x_c - x_a (m, 3) they are made of."""
    _, e1, e2, _, _ = _face_sides(shape)
    m = _cross(e1, e2)
    norm = np.linalg.norm(m, axis=1, keepdims=True)
    return m / norm, norm, e1, e2


def _nc_edges(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """Normal cycles of a surface, edge term: midpoints c_e, and attributes (v_e, N_e) with
    v_e = x_b - x_a the edge vector and N_e = sum over faces on e of eps_{f,e} u_f."""
    if shape.kind != "surface" or shape.dim != 3:
        raise ValueError("the edge normal cycle is defined for 3D surfaces")
    x = shape.vertices
    edges, side_edge, eps = _surface_edges(shape)
    u = _unit_face_normals(shape)[0]
    N = _scatter(len(edges), side_edge, eps[:, None] * np.repeat(u, 3, axis=0))
    a, b = x[edges[:, 0]], x[edges[:, 1]]
    return 0.5 * (a + b), np.concatenate([b - a, N], axis=1)


def _nc_edges_backprop(shape: Shape, gc: np.ndarray, gattr: np.ndarray) -> np.ndarray:
    n = shape.n_vertices
    edges, side_edge, eps = _surface_edges(shape)
    gv, gN = gattr[:, :3], gattr[:, 3:]
    out = _scatter(n, edges.T.reshape(-1), np.concatenate([0.5 * gc - gv, 0.5 * gc + gv]))
    # through the unit face normals: dE/du_f = sum over f's sides of eps dE/dN_e
    gu = (eps[:, None] * gN[side_edge]).reshape(-1, 3, 3).sum(axis=1)
    u, norm, e1, e2 = _unit_face_normals(shape)
    gm = (gu - np.sum(gu * u, axis=1, keepdims=True) * u) / norm
    g1, g2 = _cross(e2, gm), _cross(gm, e1)  # m = e1 x e2
    return np.asarray(out + _corner_sums(shape, np.concatenate([-g1 - g2, g1, g2])))


def _nc_edges_bound(shape: Shape, ep: np.ndarray, ea: np.ndarray) -> np.ndarray:
    x, f, n = shape.vertices, shape.elements, shape.n_vertices
    edges, side_edge, _ = _surface_edges(shape)
    per = 0.5 * ep + ea[:, 0]
    out = _scatter_sum(n, edges.T.reshape(-1), np.concatenate([per, per]))
    # through u_f = m_f / |m_f|: |dE/du_f| <= the sum over its sides, |d u / d m| <= 1 / |m|
    gm = ea[side_edge, 1].reshape(-1, 3).sum(axis=1) / _unit_face_normals(shape)[1][:, 0]
    return np.asarray(out + _scatter_sum(n, f.T.reshape(-1), (gm[:, None] * _opposite_sides(x, f)).T.reshape(-1)))


GAUSS2 = (0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0))  # nodes on [0, 1], weights 1/2


def _nc_edges_gauss2(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """The edge term with two Gauss-Legendre nodes per edge: points c_e + (s - 1/2) v_e,
    attributes (v_e / 2, N_e), so that each pair of nodes carries its weight 1/4."""
    mid = representation(shape, "nc_edges")
    v, N = mid.attrs[:, :3], mid.attrs[:, 3:]
    pts = np.concatenate([mid.points + (s - 0.5) * v for s in GAUSS2])
    attrs = np.concatenate([np.concatenate([0.5 * v, N], axis=1)] * 2)
    return pts, attrs


def _nc_edges_gauss2_backprop(shape: Shape, gp: np.ndarray, gattr: np.ndarray) -> np.ndarray:
    E = gp.shape[0] // 2
    gc = gp[:E] + gp[E:]
    gv = (GAUSS2[0] - 0.5) * gp[:E] + (GAUSS2[1] - 0.5) * gp[E:] + 0.5 * (gattr[:E, :3] + gattr[E:, :3])
    gN = gattr[:E, 3:] + gattr[E:, 3:]
    return _nc_edges_backprop(shape, gc, np.concatenate([gv, gN], axis=1))


def _nc_edges_gauss2_bound(shape: Shape, ep: np.ndarray, ea: np.ndarray) -> np.ndarray:
    E = ep.shape[0] // 2
    ec = ep[:E] + ep[E:]
    ev = abs(GAUSS2[0] - 0.5) * ep[:E] + abs(GAUSS2[1] - 0.5) * ep[E:] + 0.5 * (ea[:E, 0] + ea[E:, 0])
    return _nc_edges_bound(shape, ec, np.stack([ev, ea[:E, 1] + ea[E:, 1]], axis=1))


def _boundary_weights(shape: Shape) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per edge, 1 - F_e / 2 with F_e the number of faces on it (boundary 1/2, interior 0,
    non-manifold negative), and the vertices that some weighted edge touches."""
    edges, side_edge, _ = _surface_edges(shape)
    faces_on = np.bincount(side_edge, minlength=len(edges))
    w = 1.0 - 0.5 * faces_on
    used = np.unique(edges[w != 0].reshape(-1))
    return edges, w, used


def _nc_boundary(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """Normal cycles of a surface, vertex term: A_v = sum over edges e at v of
    (1 - F_e/2) unit(x_other - x_v), at the vertices where it need not vanish."""
    if shape.kind != "surface" or shape.dim != 3:
        raise ValueError("the boundary normal cycle is defined for 3D surfaces")
    x, n = shape.vertices, shape.n_vertices
    edges, w, used = _boundary_weights(shape)
    v = x[edges[:, 1]] - x[edges[:, 0]]
    u = w[:, None] * v / np.linalg.norm(v, axis=1, keepdims=True)
    A = _scatter(n, edges.T.reshape(-1), np.concatenate([u, -u]))
    return x[used], A[used]


def _nc_boundary_backprop(shape: Shape, gp: np.ndarray, gA: np.ndarray) -> np.ndarray:
    x, n = shape.vertices, shape.n_vertices
    edges, w, used = _boundary_weights(shape)
    v = x[edges[:, 1]] - x[edges[:, 0]]
    length = np.linalg.norm(v, axis=1, keepdims=True)
    u = v / length
    full = np.zeros((n, 3))
    full[used] = gA
    g = w[:, None] * (full[edges[:, 0]] - full[edges[:, 1]])
    gv = (g - np.sum(g * u, axis=1, keepdims=True) * u) / length
    out = _scatter(n, edges.T.reshape(-1), np.concatenate([-gv, gv]))
    out[used] += gp
    return out


def _nc_boundary_bound(shape: Shape, ep: np.ndarray, ea: np.ndarray) -> np.ndarray:
    x, n = shape.vertices, shape.n_vertices
    edges, w, used = _boundary_weights(shape)
    length = np.linalg.norm(x[edges[:, 1]] - x[edges[:, 0]], axis=1)
    out = _unit_edge_bound(n, edges, length, w, ea[:, 0], used)
    out[used] += ep
    return out


def _measure(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    assert shape.weights is not None, "a measure is of a point set"
    return np.array(shape.vertices, dtype=np.float64), shape.weights[:, None].astype(np.float64)


def _measure_backprop(shape: Shape, gp: np.ndarray, ga: np.ndarray) -> np.ndarray:
    # each element is its own vertex, in order; the weights are data, not moved
    return np.array(gp, dtype=np.float64)


def _measure_bound(shape: Shape, ep: np.ndarray, ea: np.ndarray) -> np.ndarray:
    return np.asarray(ep, dtype=np.float64)


# name -> (shape -> (points, attrs), (shape, gp, ga) -> vertex gradient, its bound)
_REPRESENTATIONS = {
    "currents": (_currents, _currents_backprop, _currents_bound),
    "normal_cycle": (_normal_cycle, _normal_cycle_backprop, _normal_cycle_bound),
    "varifold": (_varifold, _varifold_backprop, _varifold_bound),
    "nc_edges": (_nc_edges, _nc_edges_backprop, _nc_edges_bound),
    "nc_edges_gauss2": (_nc_edges_gauss2, _nc_edges_gauss2_backprop, _nc_edges_gauss2_bound),
    "nc_boundary": (_nc_boundary, _nc_boundary_backprop, _nc_boundary_bound),
    "measure": (_measure, _measure_backprop, _measure_bound),
}


def names_for(shape: Shape) -> tuple[str, ...]:
    """The representations that exist for this shape."""
    if shape.kind == "points":
        return ("measure",)
    if shape.kind == "curve":
        return ("currents", "normal_cycle", "varifold")
    if shape.dim == 3:
        return ("currents", "varifold", "nc_edges", "nc_boundary")
    return ("currents", "varifold")


def representation(shape: Shape, name: str) -> Elements:
    """The ``name`` representation of ``shape``, computed once and kept on it."""
    return shape.cached(name, lambda: _elements(shape, name, *_REPRESENTATIONS[name][0](shape)))


def attach(shape: Shape, name: str, points: np.ndarray, attrs: np.ndarray) -> Elements:
    """Keep already computed (e.g. stored) points and attributes on ``shape``."""
    return shape.cached(name, lambda: _elements(shape, name, points, attrs))


def _elements(shape: Shape, name: str, points: np.ndarray, attrs: np.ndarray) -> Elements:
    _, backprop, bound = _REPRESENTATIONS[name]
    return Elements(points, attrs, functools.partial(backprop, shape), functools.partial(bound, shape))


def all_representations(shape: Shape) -> dict[str, Elements]:
    """Every representation that exists for ``shape`` (what the store keeps at ingest)."""
    return {name: representation(shape, name) for name in names_for(shape)}


def currents(shape: Shape) -> Elements:
    return representation(shape, "currents")


def normal_cycle(shape: Shape) -> Elements:
    return representation(shape, "normal_cycle")


def varifold(shape: Shape) -> Elements:
    return representation(shape, "varifold")
