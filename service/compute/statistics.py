"""A population's statistics: the medoid and kernel PCA of a distance matrix, and the
principal modes of an atlas's momenta in the deformation's metric (tangent-space PCA).

Both PCAs diagonalise a centred Gram matrix G (N, N) of the subjects: for currents,
<S_i, S_j> recovered from the squared distances alone (G = -1/2 C D C, C the centring
matrix: classical MDS, exactly the Gram matrix of the centred currents); for momenta,
G_ij = (p_i - p_mean)' K(q, q) (p_j - p_mean). With G = U diag(l) U', a mode's explained
variance is l_m / sum(l), subject i's score on it sqrt(l_m) U_im (scores sum to zero over
the subjects, and the squared scores of a mode sum to l_m).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import lddmm

# eigenvalues below this fraction of the largest are rounding's, not modes
RELATIVE_FLOOR = 1e-12


@dataclasses.dataclass
class Components:
    """Principal components of N subjects: eigenvalues (M,) descending, the fractions of
    the total they explain (M,), the subjects' scores (N, M)."""

    eigenvalues: np.ndarray
    explained_variance: np.ndarray
    scores: np.ndarray
    vectors: np.ndarray  # (N, M) orthonormal eigenvectors of the centred Gram matrix


def centred(gram: np.ndarray) -> np.ndarray:
    """C G C (N, N) for a Gram matrix G, C = I - 1 1' / N."""
    g = np.asarray(gram, float)
    g = g - g.mean(axis=0, keepdims=True)
    return np.asarray(g - g.mean(axis=1, keepdims=True))


def components(gram_centred: np.ndarray, most: int | None = None) -> Components:
    """The principal components of a centred Gram matrix (N, N): at most ``most`` (and at
    most N - 1), those whose eigenvalue is above RELATIVE_FLOOR of the largest."""
    g = 0.5 * (gram_centred + gram_centred.T)
    n = len(g)
    w, v = np.linalg.eigh(g)
    order = np.argsort(w)[::-1]
    w, v = w[order], v[:, order]
    total = float(np.sum(np.clip(w, 0.0, None)))
    keep = w > RELATIVE_FLOOR * max(float(w[0]) if n else 0.0, 0.0)
    keep[max(n - 1, 0) :] = False
    if most is not None:
        keep[int(most) :] = False
    w, v = w[keep], v[:, keep]
    # a sign per mode, fixed so that the subject with the largest |score| scores positively
    signs = np.sign(v[np.argmax(np.abs(v), axis=0), np.arange(v.shape[1])])
    v = v * np.where(signs == 0, 1.0, signs)
    return Components(w, w / total if total > 0 else np.zeros_like(w), v * np.sqrt(w), v)


def gram_from_distances(d2: np.ndarray) -> np.ndarray:
    """The centred Gram matrix (N, N) of the shapes' currents from their squared distances
    (N, N): -1/2 C D C."""
    d = np.asarray(d2, float)
    return centred(-0.5 * (0.5 * (d + d.T)))


def medoid(d2: np.ndarray) -> int:
    """The row (a shape of a square matrix (N, N)) with the least sum of squared distances
    to the others (the first of equals)."""
    return int(np.argmin(np.asarray(d2, float).sum(axis=1)))


def nearest(d2: np.ndarray, k: int) -> np.ndarray:
    """(N, min(k, N - 1)) indices of each row's nearest other rows, ascending (ties: the
    lower index first)."""
    d = np.array(d2, float)
    np.fill_diagonal(d, np.inf)
    k = max(0, min(int(k), len(d) - 1))
    return np.argsort(d, axis=1, kind="stable")[:, :k]


@dataclasses.dataclass
class MomentaModes:
    """An atlas's principal modes: its components, the mean momenta (n, d), and each mode's
    direction (M, n, d) of unit norm in the metric p'K(q, q)p, with its standard deviation
    (M,): the template shot along t sd_m * direction_m is mode m at t standard deviations."""

    components: Components
    mean: np.ndarray
    directions: np.ndarray
    sd: np.ndarray


def momenta_modes(q: np.ndarray, momenta: np.ndarray, c: float, most: int | None = None) -> MomentaModes:
    """Tangent-space PCA of the subjects' momenta (N, n, d) at the control points q (n, d),
    in the metric of K(q, q) (c = 1 / l^2): principal geodesic analysis."""
    p = np.asarray(momenta, float)
    n_subjects = len(p)
    mean = p.mean(axis=0)
    centred_p = (p - mean).reshape(n_subjects, -1, q.shape[1])
    k = lddmm.gaussian(q, q, c)
    kp = np.einsum("ab,ibd->iad", k, centred_p)
    gram = np.einsum("iad,jad->ij", centred_p, kp)
    comp = components(centred(gram), most)
    # direction_m = sum_i U_im (p_i - mean) / sqrt(l_m): unit K-norm
    directions = np.einsum("im,iad->mad", comp.vectors, centred_p) / np.sqrt(comp.eigenvalues)[:, None, None]
    sd = np.sqrt(comp.eigenvalues / max(n_subjects - 1, 1))
    return MomentaModes(comp, mean, directions, sd)
