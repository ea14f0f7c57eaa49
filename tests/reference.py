"""A float64 numpy reference for every metric, written from metrics.md without the service's
geometry code: dense pair sums over blocks, and central finite differences for gradients.

A shape here is a plain tuple ``(vertices (n, d), elements (m, 3 | 2))``, a point set's
``(points (n, d), weights (n,))``; 2D shapes have 2 columns. A metric is the api.md dict
with ``lengthscale`` a number or a list.
"""

from __future__ import annotations

import math

import numpy as np

BLOCK = 512


def _scales(spec):
    ls = spec["lengthscale"]
    return list(ls) if isinstance(ls, (list, tuple)) else [ls]


def point_kernel(spec, P, Q):
    """(m, m') matrix of k(p_i, q_j), summed over the lengthscales."""
    r2 = ((P[:, None, :] - Q[None, :, :]) ** 2).sum(-1)
    out = np.zeros_like(r2)
    for l in _scales(spec):
        if spec.get("kernel", "gaussian") == "gaussian":
            out += np.exp(-r2 / (2 * l * l))
        else:
            out += 1.0 / (1.0 + r2 / (l * l))
    return out


def currents_elements(x, el):
    """Centres and normals (area-weighted; a 2D surface's normal is its z component)."""
    if el.shape[1] == 2:
        return 0.5 * (x[el[:, 0]] + x[el[:, 1]]), x[el[:, 1]] - x[el[:, 0]]
    a, b, c = x[el[:, 0]], x[el[:, 1]], x[el[:, 2]]
    if x.shape[1] == 3:
        n = 0.5 * np.cross(b - a, c - a)
    else:
        e1, e2 = b - a, c - a
        n = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])[:, None]
    return (a + b + c) / 3.0, n


def normal_cycle_elements(x, el):
    """Vertices on edges and U_i = sum of unit vectors from i along its edges."""
    U = np.zeros_like(x)
    for a, b in el:
        u = (x[b] - x[a]) / np.linalg.norm(x[b] - x[a])
        U[a] += u
        U[b] -= u
    used = np.unique(el)
    return x[used], U[used]


def _pair(spec, A, B):
    metric = spec.get("metric", "currents")
    if metric in ("currents", "normal_cycles", "measure"):  # a measure's A, B: its weights, (n, 1)
        return A @ B.T
    wa, wb = np.linalg.norm(A, axis=1), np.linalg.norm(B, axis=1)
    s = (A / wa[:, None]) @ (B / wb[:, None]).T
    if spec.get("orientation", "oriented") == "unoriented":
        g = s * s
    else:
        sn = spec.get("normal_lengthscale", 0.5)
        g = np.exp(2.0 * (s - 1.0) / sn**2)
    return wa[:, None] * wb[None, :] * g


def _constant(spec, dim):
    if spec.get("metric", "currents") != "normal_cycles":
        return 1.0
    if spec.get("normalization", "seed") == "seed":
        return math.pi**2 / 4
    return 4.0 if dim == 2 else math.pi**2


def elements(spec, shape):
    x, el = shape
    if spec.get("metric", "currents") == "measure":  # each point a mass of its weight
        return x, np.asarray(el, float)[:, None]
    if spec.get("metric", "currents") == "normal_cycles":
        return normal_cycle_elements(x, el)
    return currents_elements(x, el)


def inner(spec, S, T):
    """<S, T> as a blocked dense sum in float64."""
    if spec.get("metric") == "normal_cycles" and S[1].ndim == 2 and S[1].shape[1] == 3:
        return surface_normal_cycle_inner(spec, S, T)
    P, A = elements(spec, S)
    Q, B = elements(spec, T)
    total = 0.0
    for i in range(0, len(P), BLOCK):
        for j in range(0, len(Q), BLOCK):
            k = point_kernel(spec, P[i : i + BLOCK], Q[j : j + BLOCK])
            total += float((k * _pair(spec, A[i : i + BLOCK], B[j : j + BLOCK])).sum())
    return _constant(spec, S[0].shape[1]) * total


def squared_distance(spec, S, T):
    """(d^2, <S,S> + <T,T>): the value and the scale the accuracy bounds refer to."""
    ss, tt = inner(spec, S, S), inner(spec, T, T)
    return ss - 2 * inner(spec, S, T) + tt, ss + tt


_ONCE: dict = {}


def once(key, make):
    """``make()``, made once for ``key`` in this test session (a float64 reference that
    several parametrised tests compare with, e.g. both precisions)."""
    if key not in _ONCE:
        _ONCE[key] = make()
    return _ONCE[key]


def fd_gradient(spec, S, T, h=None, which="source"):
    """Central finite differences of d^2 in every vertex coordinate of S (or T): of the terms
    that move with it, <Y, Y> - 2 <Y, other> (the fixed shape's self-term cancels)."""
    x, el = S if which == "source" else T
    other = T if which == "source" else S
    if h is None:
        h = 1e-5 * float(np.ptp(x, axis=0).max())

    def moving(y):
        return inner(spec, (y, el), (y, el)) - 2 * inner(spec, (y, el), other)

    grad = np.zeros_like(x)
    for i in range(x.shape[0]):
        for c in range(x.shape[1]):
            vals = []
            for sign in (1, -1):
                y = x.copy()
                y[i, c] += sign * h
                vals.append(moving(y))
            grad[i, c] = (vals[0] - vals[1]) / (2 * h)
    return grad


# ------------------------------------------------------------------ normal cycles of surfaces

GAUSS2 = (0.5 - 0.5 / math.sqrt(3.0), 0.5 + 0.5 / math.sqrt(3.0))


def surface_normal_cycle_elements(x, faces, quadrature="midpoint"):
    """Edge term (points, t, N, weight) and boundary term (points, A), written with plain
    loops from metrics.md: N_e = sum_f eps_{f,e} u_f, A_v = sum_e (1 - F_e/2) unit(x_o - x_v)."""
    sides = {}
    unit = []
    for fi, (a, b, c) in enumerate(faces):
        m = np.cross(x[b] - x[a], x[c] - x[a])
        unit.append(m / np.linalg.norm(m))
        for p, q in ((a, b), (b, c), (c, a)):
            key = (min(p, q), max(p, q))
            sides.setdefault(key, []).append((fi, 1.0 if p < q else -1.0))
    pts, ts, Ns, ws = [], [], [], []
    A = {}
    for (a, b), on in sides.items():
        t = x[b] - x[a]
        N = sum(eps * unit[fi] for fi, eps in on)
        nodes = [(0.5, 1.0)] if quadrature == "midpoint" else [(s, 0.5) for s in GAUSS2]
        for s, w in nodes:
            pts.append(x[a] + s * t)
            ts.append(t)
            Ns.append(N)
            ws.append(w)
        coef = 1.0 - len(on) / 2.0
        if coef != 0:
            u = t / np.linalg.norm(t)
            A[a] = A.get(a, 0.0) + coef * u
            A[b] = A.get(b, 0.0) - coef * u
    verts = sorted(A)
    bpts = np.array([x[v] for v in verts]).reshape(-1, 3)
    bA = np.array([A[v] for v in verts]).reshape(-1, 3)
    return (np.array(pts), np.array(ts), np.array(Ns), np.array(ws)), (bpts, bA)


def surface_normal_cycle_inner(spec, S, T):
    """<N(S), N(T)> = 4 sum [int int k] <t,t'><N,N'> + pi^2 sum k <A, A'>, dense float64."""
    q = spec.get("quadrature", "midpoint")
    (P, t, N, w), (BP, BA) = surface_normal_cycle_elements(*S, q)
    (Q, t2, N2, w2), (BQ, BB) = surface_normal_cycle_elements(*T, q)
    edge = (point_kernel(spec, P, Q) * (t @ t2.T) * (N @ N2.T) * np.outer(w, w2)).sum()
    vertex = (point_kernel(spec, BP, BQ) * (BA @ BB.T)).sum() if len(BP) and len(BQ) else 0.0
    return 4.0 * edge + math.pi**2 * vertex
