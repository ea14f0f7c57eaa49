"""A brute-force quadrature of the normal cycle of a triangle mesh, independent of the closed
form in metrics.md, for a few tiny meshes.

The normal cycle is additive, so for a mesh (the union of its closed triangles)

    N(S) = sum_f N(f) - sum_e (F_e - 1) N(e) + sum_v c_v N(v)

with N of a closed triangle, segment and point built from their normal cones:
- a triangle f: two planar sheets (normals +-u_f), over each edge a half circle of normals
  {n perp t, n . nu >= 0} (nu the outward in-plane normal), at each corner the spherical
  lune {n . d1 <= 0, n . d2 <= 0} (d1, d2 the unit edge directions from the corner);
- a segment: a full circle of normals over it, a hemisphere {n . d <= 0} at each end;
- a point: the whole sphere.
Oriented as usual (every Lipschitz-Killing curvature form non-negative on a convex set), the
tangent 2-vectors are: sheets ~ the spatial area element along n, edge parts
(t, 0) ^ (0, n x t), vertex parts the sphere's area element ~ n. Pieces of different types
are orthogonal, so with a constant normal kernel

    <N(S), N(T)> = sum_{f,f'} [int int k] <S_f, S_f'>                       (sheets)
                 + sum_{e,e'} [int_e int_e' k] <t_e, t_e'> <W_e, W_e'>      (edge circles)
                 + sum_{v,v'} k(x_v, y_v') <V_v, V_v'>                      (vertex regions)

where S_f = sum of the sheets' normals, W_e = int over e's arcs of (n x t) dtheta and
V_v = int over v's spherical regions of n dA, each integral done here by Gauss quadrature
over the arcs and regions themselves (never by the closed form's N_e or A_v).
"""

from __future__ import annotations

import numpy as np

import reference as ref


def _gauss(a: float, b: float, nodes: int):
    s, w = np.polynomial.legendre.leggauss(nodes)
    return 0.5 * (b - a) * s + 0.5 * (a + b), 0.5 * (b - a) * w


def _frame(z: np.ndarray):
    """Two unit vectors completing z to a right-handed orthonormal frame."""
    z = z / np.linalg.norm(z)
    e1 = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(z, e1), z


def _sphere_patch(e1, e2, z, theta, phi, nodes):
    """int of n dA over {theta in theta, phi in phi} in spherical coordinates about z."""
    th, wt = _gauss(*theta, nodes)
    ph, wp = _gauss(*phi, nodes)
    T, P = np.meshgrid(th, ph, indexing="ij")
    W = np.outer(wt, wp) * np.sin(T)
    n = (np.sin(T) * np.cos(P))[..., None] * e1 + (np.sin(T) * np.sin(P))[..., None] * e2 + np.cos(T)[..., None] * z
    return (W[..., None] * n).sum(axis=(0, 1))


def hemisphere(d, nodes=48):
    """int of n dA over {n . d <= 0}."""
    e1, e2, z = _frame(np.asarray(d, float))
    return _sphere_patch(e1, e2, z, (np.pi / 2, np.pi), (0.0, 2 * np.pi), nodes)


def lune(d1, d2, nodes=48):
    """int of n dA over {n . d1 <= 0, n . d2 <= 0}: in coordinates about d1 x d2 the region is
    every theta and an interval of phi of length pi - angle(d1, d2)."""
    z = np.cross(d1, d2)
    z /= np.linalg.norm(z)
    e1 = d1 / np.linalg.norm(d1)
    e2 = np.cross(z, e1)
    beta = np.arctan2(d2 @ e2, d2 @ e1)  # in (0, pi): z = d1 x d2
    return _sphere_patch(e1, e2, z, (0.0, np.pi), (beta + np.pi / 2, 1.5 * np.pi), nodes)


def arc(t, nu, nodes=48):
    """int of (n x t) dtheta over the half circle {n perp t, n . nu >= 0}."""
    m = np.cross(t, nu)
    th, w = _gauss(-np.pi / 2, np.pi / 2, nodes)
    n = np.cos(th)[:, None] * nu + np.sin(th)[:, None] * m
    return (w[:, None] * np.cross(n, t)).sum(axis=0)


def full_circle(t, nodes=64):
    """int of (n x t) dtheta over the whole circle perpendicular to t (zero, to rounding)."""
    e1, e2, _ = _frame(t)
    th, w = _gauss(0.0, 2 * np.pi, nodes)
    n = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    return (w[:, None] * np.cross(n, t)).sum(axis=0)


def pieces(x, faces):
    """The mesh's normal cycle, integrated over normals: per face S_f, per edge (t, W_e), per
    vertex V_v, with the inclusion-exclusion coefficients of the closed cells."""
    x = np.asarray(x, float)
    sheets, edges, vertex = [], {}, {}
    for f in faces:
        a, b, c = x[f[0]], x[f[1]], x[f[2]]
        u = np.cross(b - a, c - a)
        u /= np.linalg.norm(u)
        sheets.append(u + (-u))  # the two sheets' normals, each with its own orientation
        for i in range(3):
            p, q, o = f[i], f[(i + 1) % 3], f[(i + 2) % 3]
            lo, hi = min(p, q), max(p, q)
            t = (x[hi] - x[lo]) / np.linalg.norm(x[hi] - x[lo])
            w = x[lo] - x[o]
            nu = w - (w @ t) * t
            entry = edges.setdefault((lo, hi), [t, np.zeros(3), 0])
            entry[1] = entry[1] + arc(t, nu / np.linalg.norm(nu))
            entry[2] += 1
        for i in range(3):
            v, p, q = f[i], f[(i + 1) % 3], f[(i + 2) % 3]
            d1 = (x[p] - x[v]) / np.linalg.norm(x[p] - x[v])
            d2 = (x[q] - x[v]) / np.linalg.norm(x[q] - x[v])
            vertex[v] = vertex.get(v, 0.0) + lune(d1, d2)
    for (lo, hi), (t, W, F) in edges.items():
        # - (F_e - 1) N(segment): its full circle, and a hemisphere at each end
        edges[(lo, hi)][1] = W - (F - 1) * full_circle(t)
        vertex[lo] = vertex[lo] - (F - 1) * hemisphere(t)
        vertex[hi] = vertex[hi] - (F - 1) * hemisphere(-t)
    # + c_v N(point): the whole sphere integrates n to zero, whatever c_v is
    return np.array(sheets), edges, vertex


def inner(spec, S, T, nodes=24):
    """<N(S), N(T)> by the brute force above; edge and face integrals of k by Gauss rules."""
    (xs, fs), (xt, ft) = S, T
    sheets_s, edges_s, verts_s = pieces(xs, fs)
    sheets_t, edges_t, verts_t = pieces(xt, ft)
    total = 0.0
    # sheets: every S_f vanishes (the two sides of a face cancel pointwise)
    assert np.abs(sheets_s).max() == 0 and np.abs(sheets_t).max() == 0
    s, w = _gauss(0.0, 1.0, nodes)
    for (a, b), (t, W, _) in edges_s.items():
        pa = xs[a] + s[:, None] * (xs[b] - xs[a])
        la = np.linalg.norm(xs[b] - xs[a])
        for (c, d), (t2, W2, _) in edges_t.items():
            pb = xt[c] + s[:, None] * (xt[d] - xt[c])
            lb = np.linalg.norm(xt[d] - xt[c])
            kint = la * lb * (w[:, None] * w[None, :] * ref.point_kernel(spec, pa, pb)).sum()
            total += kint * (t @ t2) * (W @ W2)
    for v, V in verts_s.items():
        for v2, V2 in verts_t.items():
            total += ref.point_kernel(spec, xs[v][None], xt[v2][None])[0, 0] * (V @ V2)
    return total


def squared_distance(spec, S, T):
    ss, tt = inner(spec, S, S), inner(spec, T, T)
    return ss - 2 * inner(spec, S, T) + tt, ss + tt
