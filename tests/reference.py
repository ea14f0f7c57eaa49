"""A float64 numpy reference for every metric, written from metrics.md without the service's
geometry code: dense pair sums over blocks, and central finite differences for gradients.

A shape here is a plain tuple ``(vertices (n, d), elements (m, 3 | 2))``; 2D shapes have
2 columns. A metric is the api.md dict with ``lengthscale`` a number or a list.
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
    if metric in ("currents", "normal_cycles"):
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
    if spec.get("metric", "currents") == "normal_cycles":
        return normal_cycle_elements(x, el)
    return currents_elements(x, el)


def inner(spec, S, T):
    """<S, T> as a blocked dense sum in float64."""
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


def fd_gradient(spec, S, T, h=None, which="source"):
    """Central finite differences of d^2 in every vertex coordinate of S (or T)."""
    x = (S if which == "source" else T)[0]
    if h is None:
        h = 1e-5 * float(np.ptp(x, axis=0).max())
    grad = np.zeros_like(x)
    for i in range(x.shape[0]):
        for c in range(x.shape[1]):
            vals = []
            for sign in (1, -1):
                y = x.copy()
                y[i, c] += sign * h
                if which == "source":
                    vals.append(squared_distance(spec, (y, S[1]), T)[0])
                else:
                    vals.append(squared_distance(spec, S, (y, T[1]))[0])
            grad[i, c] = (vals[0] - vals[1]) / (2 * h)
    return grad
